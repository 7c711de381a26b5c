"""The latest-frame-wins worker: the newest item only, and a slow worker that yields."""
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from overlay_nodes.registration.worker import LatestWorker


def test_an_item_that_arrives_while_busy_replaces_the_waiting_one():
    started, release, done = threading.Event(), threading.Event(), []

    def process(item):
        started.set()
        release.wait(5)
        done.append(item)

    worker = LatestWorker(process)
    worker.start()
    assert worker.submit(1) is None
    assert started.wait(5)                 # 1 is being processed
    assert worker.submit(2) is None
    assert worker.submit(3) == 2           # 2 waited, and is handed back as skipped
    release.set()
    for _ in range(100):
        if len(done) == 2:
            break
        threading.Event().wait(0.05)
    assert done == [1, 3]


_CHILD = """
import threading
from overlay_nodes.registration.worker import LatestWorker
done = threading.Event()
worker = LatestWorker(lambda item: done.set(), nice=5, whole_process=True)
worker.start()
worker.submit(1)
assert done.wait(10)
print(open('/proc/self/autogroup').read().split()[-1])
"""


def _autogroup_nice() -> str | None:
    """This process's autogroup niceness, None where there is none to read."""
    try:
        fields = Path('/proc/self/autogroup').read_text().split()
        return fields[-1] if fields and fields[-1].lstrip('-').isdigit() else None
    except OSError:
        return None


@pytest.mark.skipif(_autogroup_nice() is None, reason='no autogroups here')
@pytest.mark.parametrize('own_session', [True, False])
def test_a_whole_process_worker_nices_its_own_autogroup_only(own_session):
    """Led by a session of its own (as the launcher starts a node), the process's group
    takes the worker's niceness; sharing the session's group, it leaves the group alone."""
    before = _autogroup_nice()
    out = subprocess.run([sys.executable, '-c', _CHILD], capture_output=True, text=True,
                         timeout=60, start_new_session=own_session)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ('5' if own_session else before)
    assert _autogroup_nice() == before
