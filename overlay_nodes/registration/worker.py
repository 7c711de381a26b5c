"""Latest frame wins: a worker thread that always takes the newest item, never a queue.

A slow stage (a silhouette method takes tens of milliseconds) must not fall behind the
stream: an item that arrives while the worker is busy replaces the one waiting, and the
replaced one is handed back to the caller to report as skipped.
"""
from __future__ import annotations

import errno
import os
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ['LatestWorker', 'SKIPPED']

# The status message of a frame replaced while the worker was busy: no result, to a display.
SKIPPED = 'skipped: registration busy with an earlier frame'


class LatestWorker:
    """Runs ``process(item)`` in a daemon thread on the newest submitted item.

    Args:
        process: called in the worker's thread; an exception is passed to ``on_error``
            and the worker goes on.
        on_error: called with the exception of a failed item.
        nice: added to the thread's scheduling niceness (Linux), so that a long
            computation yields the cores to the stages a display waits on.
        whole_process: also give the process's own scheduling group that niceness, where
            the process leads its session (a node the launcher starts): Linux shares the
            cores between such groups (autogroups) before a thread's niceness counts within
            one, so the thread's alone does not yield to the other nodes' processes. Only
            for a process whose other threads' work is short (they are slowed alike).
        setup: called first in the worker's thread (items submitted meanwhile wait, the
            newest only); an exception goes to ``on_error``.
    """

    def __init__(self, process: Callable[[Any], None],
                 on_error: Callable[[Exception], None] = lambda exc: None, *,
                 nice: int = 0, whole_process: bool = False,
                 setup: Callable[[], None] | None = None):
        self._process, self._on_error, self._nice = process, on_error, nice
        self._whole_process = whole_process
        self._setup = setup
        self._mailbox: Any = None
        self._wake = threading.Condition()
        self._thread = threading.Thread(target=self._work, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, item: Any) -> Any:
        """Hand the worker ``item``; returns the item it replaced (skipped), or None."""
        with self._wake:
            skipped, self._mailbox = self._mailbox, item
            self._wake.notify()
        return skipped

    def _work(self) -> None:
        if self._nice:
            try:    # per thread on Linux: the thread's id is its scheduling entity
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                               os.getpriority(os.PRIO_PROCESS, 0) + self._nice)
            except (OSError, AttributeError):
                pass
            if self._whole_process:
                _nice_own_autogroup(self._nice)
        if self._setup is not None:
            try:
                self._setup()
            except Exception as exc:  # noqa: BLE001 (the items may still be processed)
                self._on_error(exc)
        while True:
            with self._wake:
                while self._mailbox is None:
                    self._wake.wait()
                item, self._mailbox = self._mailbox, None
            try:
                self._process(item)
            except Exception as exc:  # noqa: BLE001 (a bad item must not end the worker)
                self._on_error(exc)


def _nice_own_autogroup(nice: int, tries: int = 5) -> bool:
    """Raise the niceness of the process's autogroup (Linux) to ``nice``, only where the
    group is its own: a process that does not lead its session shares its group with the
    session's others (a terminal's shell and what else runs from it), which must not slow
    down. Whether the group has that niceness now. Autogroups apply only to processes in
    the root CPU cgroup: elsewhere (a container, a systemd slice with the CPU controller)
    the write succeeds and changes nothing, as does the thread's niceness then. The kernel
    refuses (EAGAIN) an unprivileged write within a tenth of a second of another
    anywhere: tried again a few times."""
    try:
        if os.getsid(0) != os.getpid():
            return False
        with open('/proc/self/autogroup') as f:     # "/autogroup-N nice K"
            if int(f.read().split()[-1]) >= nice:
                return True
        for attempt in range(tries):
            try:
                with open('/proc/self/autogroup', 'w') as f:
                    f.write(str(nice))
                return True
            except OSError as exc:
                if exc.errno != errno.EAGAIN or attempt == tries - 1:
                    raise
                time.sleep(0.12)
    except (OSError, ValueError, IndexError, AttributeError):   # no autogroups here
        pass
    return False
