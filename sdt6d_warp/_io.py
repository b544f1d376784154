"""Writing output files so that no partial file is ever left behind.

Every file the library writes (PLY, PNG, JSON, BOP CSV) goes through a temporary file in the
target's folder and an atomic rename: a reader sees the old file or the whole new one, and a
failed write removes its temporary file. The result gets the permissions a plain open() would
give (0666 less the umask), not the 0600 of a temporary file.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes, make_parents: bool = False) -> None:
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if make_parents:
        folder.mkdir(parents=True, exist_ok=True)
    elif not folder.is_dir():
        raise FileNotFoundError(f"{path}: the folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_write_text(path: str | os.PathLike, text: str, make_parents: bool = False) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), make_parents)
