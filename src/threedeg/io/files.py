"""Input files are regular files: checked before they are opened."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from threedeg.errors import InputError

_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def require_regular_file(path: str | Path) -> None:
    """Refuse anything but a regular file (links followed): opening a FIFO blocks until a writer comes, and a
    device such as /dev/zero never ends. A path that cannot be stat'ed is left to the open that follows, so
    that its error stays the reader's own."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return
    if not stat.S_ISREG(mode):
        kind = next((name for test, name in _KINDS if test(mode)), "not a file")
        raise InputError(f"{path}: not a regular file ({kind})")
