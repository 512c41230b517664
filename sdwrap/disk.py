"""A full disk, said once: the error the shard writer and the checkpoints raise for it.

The low-level writers each report ENOSPC their own way (Python an `OSError`, ArrayRecord's C++
writer a `RuntimeError` with the strerror text, tensorstore under Orbax a `ValueError` with
RESOURCE_EXHAUSTED and `os_error_code='28'`); callers delete what they wrote and raise one
`NoSpaceError` whose message names the directory, the space needed and the space free.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path


class NoSpaceError(OSError):
    """The disk filled up while writing; what the write had made is already deleted."""

    def __init__(self, message: str):
        super().__init__(errno.ENOSPC, message)

    def __str__(self) -> str:
        return self.strerror


def is_no_space(error: BaseException | None) -> bool:
    """Whether `error`, or an error it came from, is a full disk."""
    while error is not None:
        if isinstance(error, OSError) and error.errno == errno.ENOSPC:
            return True
        text = str(error)
        if os.strerror(errno.ENOSPC) in text or f"os_error_code='{errno.ENOSPC}'" in text:
            return True
        error = error.__cause__ or error.__context__
    return False


def megabytes(size: float) -> str:
    return f"{size / 1e6:.1f} MB"


def free_space(directory: str | Path) -> str:
    return megabytes(shutil.disk_usage(directory).free)
