"""File writes that never leave half a file behind."""

from __future__ import annotations

import os
from pathlib import Path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write temp, fsync, rename: readers see the old file or the new one, never a half."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def fsync_dir(folder: str | os.PathLike) -> None:
    """Make a rename or a new entry in ``folder`` durable (best effort where the OS cannot)."""
    try:
        dfd = os.open(folder, os.O_DIRECTORY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


# ---------------------------------------------------------------- signed artefacts: no silent replace

def refuse_existing(path: str | os.PathLike, force: bool, what: str) -> None:
    """An existing output (a file, or a folder that is not empty) is refused unless ``force``: one line, exit 2.

    Signed bundles and model folders are never replaced silently: two bundles with the same
    version and different contents make a robot that took the first refuse the second.
    """
    from .errors import UserInputError

    p = Path(path)
    if force or not p.exists() or (p.is_dir() and not any(p.iterdir())):
        return
    raise UserInputError(f"{p} exists: refusing to replace {what} (pass --force to replace it)")


def replace_dir(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Put the finished folder ``tmp`` at ``path``: the old one (if any) moved aside, then removed."""
    import shutil

    tmp, path = Path(tmp), Path(path)
    old = path.with_name(f".{path.name}.old{os.getpid()}")
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    if old.exists():
        shutil.rmtree(old) if old.is_dir() else old.unlink()
    fsync_dir(path.parent)


class staged_dir:  # noqa: N801 - used as a context manager, like a function
    """``with staged_dir(out) as tmp:`` write everything into ``tmp`` (a hidden sibling of ``out``);
    on success it becomes ``out`` by rename, on any exception (Ctrl-C included) it is removed and
    ``out`` is left as it was: an interrupted write leaves nothing."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}")

    def __enter__(self) -> Path:
        import shutil

        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        import shutil

        if exc_type is None:
            replace_dir(self.tmp, self.path)
        elif self.tmp.exists():
            shutil.rmtree(self.tmp, ignore_errors=True)
