"""Node processes forked from a server that imported the nodes' code once.

Starting a node with ``python -m overlay_nodes.nodes.<name>`` spends about a second of a
core on imports (rclpy, OpenCV, trimesh, the message types) before the node does anything.
At the graph's start five such start-ups share two cores; after a crash, the new process
spends that second while the rest of the graph is running and needs the cores. Here the
standard library's fork server (``multiprocessing``'s ``forkserver`` start method) imports
the nodes' modules once, at the start of the run; every node, first or restarted, is a
fork of it that only has to build its node. Each child:

- runs in its own session (as ``start_new_session``), so a Ctrl-C on the terminal reaches
  the launcher only, which stops the graph in order;
- writes stdout and stderr to its log file;
- takes the graph's environment before ``rclpy.init`` (the fork server keeps the one it
  was started with, which must already carry the thread counts read at import);
- is titled as the command it replaces (``python -m overlay_nodes.nodes.tracker
  --ros-args ...``), so ``ps`` and ``pkill -f`` find it as before.

:class:`NodeProcess` answers like :class:`subprocess.Popen` (``pid``, ``poll``, ``wait``,
``send_signal``, ``kill``, ``returncode``), so the launcher handles both kinds alike.
"""
from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import os
import signal
import subprocess
import sys
from pathlib import Path

from .. import graph

__all__ = ['NodeProcess', 'start_fork_server', 'node_module', 'die_with_parent',
           'PACKAGE_PARENT']

# The folder that holds the overlay_nodes this process runs (as imported: a link into
# another tree is not followed).
PACKAGE_PARENT = Path(__file__).absolute().parents[2]


def node_module(name: str) -> str:
    return f'overlay_nodes.nodes.{graph.node_kind(name)}'


def start_fork_server(modules: list[str]):
    """Start the fork server (once per process) with ``modules`` imported; returns the
    ``multiprocessing`` context that forks from it.

    The server inherits this process's environment: the thread counts that numpy and torch
    read when imported must already be set here
    (:func:`overlay_nodes.launcher.processes.join_graph`).

    It imports the code this process runs (:func:`_ensure_server`).
    """
    ctx = multiprocessing.get_context('forkserver')
    ctx.set_forkserver_preload(list(modules))      # no effect once the server runs
    _ensure_server()
    return ctx


def _ensure_server() -> None:
    """Start the fork server unless it runs, from the folder that holds this
    ``overlay_nodes``: the server's import path starts with its working directory (it is
    started with ``python -c``, and Python 3.11's server does not take the caller's path),
    so an ``overlay_nodes`` folder in the caller's directory (another checkout) would
    otherwise be the graph's. Each node still works in the caller's directory, which
    ``multiprocessing`` sets in the child from the parent's at the fork. (The directory
    is the process's: nothing else here uses a relative path while it is changed.)"""
    from multiprocessing import forkserver
    here = os.getcwd()
    os.chdir(PACKAGE_PARENT)
    try:
        forkserver.ensure_running()
    finally:
        os.chdir(here)


def die_with_parent() -> None:
    """Have the kernel send this process SIGTERM when its parent dies (Linux; nothing
    elsewhere): a launcher killed outright (SIGKILL, a crash) leaves no node running on,
    and each node still ends as on SIGTERM, its bag closed. The fork server does this for
    itself (:mod:`overlay_nodes.nodes.preload`), each node for the fork server."""
    if not sys.platform.startswith('linux'):
        return
    import ctypes
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:     # it died before the request took effect
        os.kill(os.getpid(), signal.SIGTERM)


_PR_SET_PDEATHSIG = 1     # <linux/prctl.h>


def _run_node(name: str, args: list[str], log_path: str, env: dict) -> None:
    """The child: retitle, detach, log to the file, take the graph's environment, run."""
    die_with_parent()
    module = node_module(name)
    try:      # before the environment changes: setproctitle reuses its memory
        import setproctitle
        setproctitle.setproctitle(' '.join([sys.executable, '-m', module, *args]))
    except ImportError:
        pass
    os.setsid()
    fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, ValueError, OSError):
            stream.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.environ.clear()
    os.environ.update(env)
    sys.argv = [module, *args]
    code = importlib.import_module(module).main([module, *args])
    sys.exit(code or 0)


class NodeProcess:
    """One node forked from the fork server, with :class:`subprocess.Popen`'s interface."""

    def __init__(self, ctx, name: str, args: list[str], log_path: Path, env: dict):
        self.name = name
        self._proc = ctx.Process(target=_run_node, name=f'overlay-{name}',
                                 args=(name, list(args), str(log_path), dict(env)),
                                 daemon=True)
        _ensure_server()     # a server that died is started again by start(): not there
        self._proc.start()
        self.pid = self._proc.pid

    @property
    def returncode(self) -> int | None:
        return self._proc.exitcode

    def poll(self) -> int | None:
        return self._proc.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            raise subprocess.TimeoutExpired(self.name, timeout)
        return self._proc.exitcode

    def send_signal(self, sig: int) -> None:
        if self._proc.exitcode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)
