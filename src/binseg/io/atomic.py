"""Atomic file writes: a reader or a crash never sees half a file (write to a temp file, fsync, rename)."""

from __future__ import annotations

import errno
import io
import json
import os
import secrets
import zipfile
from pathlib import Path

import numpy as np

from binseg._checks import InputError

#: errno values meaning the disk (or the user's quota) is full (also read by training/loop.py).
DISK_FULL_ERRNOS = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


class DiskFullError(InputError):
    """A write failed because the disk or the user's quota is full: not the input's fault but the user's to
    fix, so the CLI reports it as one line with exit code 2."""


def _create_temp(folder: Path, name: str) -> tuple[int, str]:
    """A new, exclusive temp file beside the target. Opened with mode 0o666 so that the kernel applies the
    process's umask, as a plain open() would (mkstemp's 0o600 would make every output owner-only, and
    reading the umask means setting it, which is process-wide and races with other threads)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        temp = os.path.join(folder, f".{name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(temp, flags, 0o666), temp
        except FileExistsError:
            continue
    raise FileExistsError(f"could not create a temporary file in {folder}")


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    path = Path(path)
    temp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temp = _create_temp(path.parent, path.name)
        try:
            view = memoryview(data)
            while view:  # os.write may write less than asked (signals, pipes, some file systems)
                view = view[os.write(handle, view):]
            os.fsync(handle)
        finally:
            os.close(handle)
        os.replace(temp, path)
    except BaseException as error:
        if temp is not None and os.path.exists(temp):
            os.unlink(temp)
        if isinstance(error, OSError) and error.errno in DISK_FULL_ERRNOS:
            raise DiskFullError(f"no space left on the disk of {path.parent} while writing {path.name} "
                                f"({len(data):,} bytes); free some space or choose another output folder, "
                                "then run again (nothing half-written was left)") from None
        raise
    return path


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def atomic_write_json(path: str | os.PathLike, record) -> Path:
    text = json.dumps(record, indent=2, default=_jsonable, sort_keys=False) + "\n"
    return atomic_write_bytes(path, text.encode())


def atomic_write_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return atomic_write_bytes(path, buffer.getvalue())


def atomic_write_npz(path: str | os.PathLike, compress: bool = True, **arrays: np.ndarray) -> Path:
    """Like np.savez(_compressed), but byte-identical for identical arrays: np.savez stamps the
    current time into the zip entries, which would break reproducible datasets."""
    buffer = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buffer, "w", compression=method) as archive:
        for name, array in arrays.items():
            entry = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            entry.compress_type = method
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
            archive.writestr(entry, member.getvalue())
    return atomic_write_bytes(path, buffer.getvalue())
