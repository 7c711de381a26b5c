"""Node processes forked from the fork server: titled, detached, logged, exit codes seen."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip('rclpy')


def test_forked_node_runs_as_its_command_and_its_exit_is_seen(small_surgery, tmp_path):
    from overlay_nodes.launcher.processes import graph_environment
    from overlay_nodes.launcher.prefork import NodeProcess, start_fork_server
    _, case, _ = small_surgery
    env = graph_environment()
    ctx = start_fork_server(['overlay_nodes.nodes.tracker'])
    log = tmp_path / 'tracker.log'

    refused = NodeProcess(ctx, 'tracker', ['--ros-args', '-p', f'case:={tmp_path}/no.yaml'],
                          log, env)
    assert refused.wait(60) == 2                  # a configuration error, one line
    text = log.read_text()
    assert 'error: case file' in text and 'no.yaml' in text and 'Traceback' not in text

    node = NodeProcess(ctx, 'tracker', ['--ros-args', '-p', f'case:={case}'], log, env)
    try:
        end = time.monotonic() + 60
        while 'ready:' not in log.read_text() and node.poll() is None:
            assert time.monotonic() < end, log.read_text()
            time.sleep(0.1)
        assert node.poll() is None, log.read_text()
        title = Path(f'/proc/{node.pid}/cmdline').read_bytes()
        assert b' -m overlay_nodes.nodes.tracker --ros-args -p case:=' in title
        assert os.getsid(node.pid) == node.pid    # its own session: Ctrl-C reaches the launcher
    finally:
        node.kill()
    assert node.wait(10) == -signal.SIGKILL
    assert node.returncode == -signal.SIGKILL


_FROM_ANOTHER_FOLDER = """
import os, sys
from overlay_nodes.launcher.prefork import start_fork_server
os.chdir(sys.argv[1])               # holds another overlay_nodes, as another checkout would
ctx = start_fork_server(['overlay_nodes.graph'])
report = ("import os, overlay_nodes.graph as g; "
          f"open({sys.argv[2]!r}, 'w').write(g.__file__ + chr(10) + os.getcwd())")
child = ctx.Process(target=exec, args=(report,))
child.start()
child.join(60)
sys.exit(1 if child.exitcode is None else child.exitcode)
"""


def test_the_fork_server_imports_the_launchers_code_not_the_working_folders(tmp_path):
    """Started in a folder that holds another ``overlay_nodes`` (a second checkout), the
    nodes still run the launcher's own code, and work in the caller's folder."""
    import overlay_nodes
    other = tmp_path / 'checkout'
    (other / 'overlay_nodes').mkdir(parents=True)
    (other / 'overlay_nodes' / '__init__.py').write_text('')
    (other / 'overlay_nodes' / 'graph.py').write_text('')
    report = tmp_path / 'report.txt'
    run = subprocess.run([sys.executable, '-c', _FROM_ANOTHER_FOLDER, str(other), str(report)],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    module_file, cwd = report.read_text().splitlines()
    assert Path(module_file).resolve().parent == Path(overlay_nodes.__file__).resolve().parent
    assert Path(cwd).resolve() == other.resolve()
