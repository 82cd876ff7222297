"""Putting a folder in place whole: written under a temporary sibling, then swapped in by renames, so that a
reader (or a crash) never sees it half-written."""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path

_deferring = 0  # depth of signals_deferred blocks in the main thread
_pending: list[BaseException] = []  # what threedeg.io.outputs' handler would have raised inside such a block


@contextmanager
def signals_deferred():
    """SIGINT and SIGTERM wait until the block ends: a swap cut between its two renames would leave neither the
    old folder nor the new one in place. (The OS mask holds the signals; threedeg.io.outputs' handler also
    holds one that came just before the mask.)"""
    global _deferring
    if threading.current_thread() is not threading.main_thread():
        yield  # Python runs signal handlers in the main thread only: nothing interrupts this one
        return
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        if not _deferring and _pending:
            exc = _pending[0]
            _pending.clear()
            raise exc


def replace_dir(staged: Path, dest: Path) -> None:
    """Move the finished folder ``staged`` to ``dest``, replacing what was there (two renames on one file system;
    the old folder is deleted only once the new one is in place; no signal can fall between the two)."""
    staged, dest = Path(staged), Path(dest)
    with signals_deferred():
        if not os.path.lexists(dest):
            os.replace(staged, dest)
            return
        trash = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".old", dir=dest.parent))
        os.replace(dest, trash / "old")
        os.replace(staged, dest)
        shutil.rmtree(trash, ignore_errors=True)
