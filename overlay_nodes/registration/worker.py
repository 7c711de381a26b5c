"""Latest frame wins: a worker thread that always takes the newest item, never a queue.

A slow stage (a silhouette method takes tens of milliseconds) must not fall behind the
stream: an item that arrives while the worker is busy replaces the one waiting, and the
replaced one is handed back to the caller to report as skipped.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

__all__ = ['LatestWorker']


class LatestWorker:
    """Runs ``process(item)`` in a daemon thread on the newest submitted item.

    Args:
        process: called in the worker's thread; an exception is passed to ``on_error``
            and the worker goes on.
        on_error: called with the exception of a failed item.
    """

    def __init__(self, process: Callable[[Any], None],
                 on_error: Callable[[Exception], None] = lambda exc: None):
        self._process, self._on_error = process, on_error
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
        while True:
            with self._wake:
                while self._mailbox is None:
                    self._wake.wait()
                item, self._mailbox = self._mailbox, None
            try:
                self._process(item)
            except Exception as exc:  # noqa: BLE001 (a bad item must not end the worker)
                self._on_error(exc)
