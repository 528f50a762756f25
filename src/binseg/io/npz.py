"""NumPy files read as plain data (never pickles): every way a truncated or damaged .npz/.npy fails
(zip, zlib, npy header, short read) becomes one InputError naming the file and what to do."""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from binseg._checks import InputError

#: What np.load and reading an archive member raise on a damaged file: a torn zip directory (BadZipFile),
#: a CRC mismatch (BadZipFile), a cut deflate stream (zlib.error, EOFError), a bad npy header (ValueError).
DAMAGED_FILE_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


class DamagedFileError(InputError):
    """A file binseg reads is truncated, corrupt or not the format its name says."""


def read_npz(path: str | Path, *, what: str = "file", hint: str = "delete it and write it again") -> dict:
    """Every array of an .npz archive, fully read (so a CRC or truncation error surfaces here, not later).

    Returns {name: ndarray}. Raises DamagedFileError "<what> <path> is damaged or truncated (<cause>); <hint>".
    """
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise ValueError("it is a single .npy array, not an .npz archive")
        with archive:
            return {name: archive[name] for name in archive.files}
    except DAMAGED_FILE_ERRORS as error:
        if isinstance(error, FileNotFoundError):
            raise
        raise DamagedFileError(f"{what} {path} is damaged or truncated ({_cause(error)}); {hint}") from None


def _cause(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return text if len(text) <= 120 else text[:117] + "..."
