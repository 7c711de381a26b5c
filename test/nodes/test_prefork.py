"""Node processes forked from the fork server: titled, detached, logged, exit codes seen."""
import os
import signal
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
