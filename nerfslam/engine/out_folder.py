"""One sweep per experiment folder: ``<out>/.lock``, held for the whole sweep.

The lock is an advisory ``flock`` on ``<out>/.lock``, which also records the holder's pid.  The
kernel drops it when the holder exits, however it dies, so a lock left by a dead process is simply
taken over by the next sweep.  Problems with the folder itself (a file in its place, no permission to
write, a full disk) become :class:`OutputFolderError`, one line that names the folder.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

LOCK_NAME = ".lock"


class OutputFolderError(Exception):
    """The experiment folder cannot be used: it names the folder and what is wrong."""


def _describe(out: Path, err: OSError) -> str:
    if err.errno == errno.ENOSPC:
        return f"--out {out}: no space left on the device"
    if err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"--out {out}: not writable ({err.strerror})"
    if err.errno in (errno.ENOTDIR, errno.EEXIST):
        return f"--out {out}: a file (or a path through a file) is in the way of the folder"
    return f"--out {out}: cannot be used ({err.strerror or err})"


@contextlib.contextmanager
def hold_experiment_folder(out: Path) -> Iterator[Path]:
    """Create ``out`` if needed and hold its lock for the block.

    Raises:
        OutputFolderError: ``out`` is a file, not writable or on a full disk, or another live
            process holds its lock (the message names that process's pid).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputFolderError(f"--out {out}: is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        handle = open(out / LOCK_NAME, "a+")
    except OSError as err:
        raise OutputFolderError(_describe(out, err)) from None
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            raise OutputFolderError(f"--out {out}: another nerfslam-exp (pid {holder}) is running in this "
                                    f"folder; wait for it to finish or choose another --out") from None
        try:
            handle.seek(0)
            handle.truncate()
            handle.write(f"{os.getpid()}\n")
            handle.flush()
            os.fsync(handle.fileno())
        except OSError as err:
            raise OutputFolderError(_describe(out, err)) from None
        try:
            yield out
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
