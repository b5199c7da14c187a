"""The errors of an unreadable scan or label file, and the size check every reader starts with.

Their own module so that the format readers (``formats``) and the reader table (``io``) share
them with no import between the two: ``io`` imports the readers, the readers import only this.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["ScanFileError", "ScanFileNotFoundError", "file_size"]


class ScanFileError(ValueError):
    """A scan or label file that cannot be read as its format says (message: path, problem, numbers)."""


class ScanFileNotFoundError(ScanFileError, FileNotFoundError):
    """A scan, label or dataset path that does not exist (also a ``FileNotFoundError``)."""


def file_size(path: Path) -> int:
    """Size of a regular file in bytes; ScanFileError (or its not-found subclass) otherwise."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ScanFileNotFoundError(f"{path}: no such file") from None
    except OSError as e:
        raise ScanFileError(f"{path}: cannot stat ({e.strerror or e})") from e
    if path.is_dir():
        raise ScanFileError(f"{path}: is a directory, expected a file")
    return st.st_size
