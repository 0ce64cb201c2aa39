"""Writing outputs safely: every path checked before the first write, every file written to a
temporary file beside it and renamed into place.

So a command that fails (bad input, a full disk, an exception halfway) leaves what was there
before intact — never a truncated or half-written file — and a command with several outputs
refuses a bad path before it writes any of them.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["OutputPathError", "check_output_path", "check_output_paths", "atomic_output", "write_text_atomic",
           "write_bytes_atomic"]


class OutputPathError(ValueError):
    """An output path that cannot be written (the message names it and says why)."""


def check_output_path(path: str | os.PathLike[str], what: str = "output") -> Path:
    """``path`` as a Path if a file can be written there; :class:`OutputPathError` otherwise."""
    p = Path(path)
    if p.name in ("", ".", ".."):
        raise OutputPathError(f"{what} {os.fspath(path)!r} is not a file name")
    if p.is_dir():
        raise OutputPathError(f"{what} {os.fspath(p)} is a directory; give a file name")
    parent = p.parent
    if not parent.is_dir():
        raise OutputPathError(f"{what} {os.fspath(p)}: its directory {os.fspath(parent)} does not exist "
                              "(create it first)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputPathError(f"{what} {os.fspath(p)}: no permission to write in {os.fspath(parent)}")
    if p.exists() and not p.is_file():
        raise OutputPathError(f"{what} {os.fspath(p)} exists and is not a regular file")
    return p


def check_output_paths(**paths: str | os.PathLike[str] | None) -> None:
    """Check every given output (name → path; None skipped) before anything is written."""
    for what, path in paths.items():
        if path is not None:
            check_output_path(path, what.replace("_", " "))


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[str]:
    """Yield a temporary path beside ``path`` (same suffix, so writers that go by it still work);
    on success it is renamed onto ``path``, on an exception it is removed and ``path`` is untouched."""
    p = check_output_path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=f".tmp{p.suffix}")
    os.close(fd)
    try:
        yield tmp
        if p.exists():  # keep the old file's permissions
            os.chmod(tmp, os.stat(p).st_mode & 0o7777)
        else:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through a temporary file and a rename."""
    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename (text: encode it first, so
    its line endings are written exactly as given)."""
    with atomic_output(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
