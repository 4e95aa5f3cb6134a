"""Files written so that a kill never leaves half of one, and folder arguments checked up front.

Every artifact the package writes (models, replay buffers, evaluation chunks and tables, figures,
``evaluations.npz``) goes through :func:`atomic_target`: a temporary file in the target's folder,
fsynced, then one ``os.replace``. A reader, or a kill at any instant, sees the old file or the new
one.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_target", "atomic_write_bytes", "atomic_write_text", "check_folder"]


@contextmanager
def atomic_target(target: str | Path) -> Iterator[Path]:
    """A temporary path in ``target``'s folder, ``.<name>.<pid>.tmp``: hidden and ending in
    ``.tmp``, so a glob for the real files (``*.csv``) never picks up a write in flight, and SB3's
    ``save`` does not append a suffix to it (writers that do, like ``np.savez`` with a path, get a
    file object). On success it replaces ``target`` in one ``os.replace``; on any error it is removed."""
    target = Path(target)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_target`)."""
    with atomic_target(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_target`)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def check_folder(path: str | Path, label: str) -> Path:
    """Refuse a folder argument that is, or lies under, an existing file, or whose nearest
    existing folder is not writable, before any work is done.

    :param path: the folder (it need not exist yet)
    :param label: how the message names the argument, e.g. ``"output folder"`` or
        ``"log_folder (--log-folder)"``
    :return: ``path`` as a :class:`~pathlib.Path`
    """
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                where = "is an existing file" if p == path else f"lies under {p}, which is a file"
                raise ValueError(f"{label} {path} {where}; choose a folder path")
            if not os.access(p, os.W_OK | os.X_OK):
                raise ValueError(f"{label} {path}: {p} is not writable")
            break
    return path
