"""Atomic writes: every file or folder the package produces appears complete or not at all.

A reader (a later ``reconstruct``/``eval`` run resuming from an output folder, a user's script) must never
see a half-written file after a crash, a Ctrl-C or a full disk. Everything is written under a temporary
name in the destination's own folder (same file system, so the final ``os.replace`` is one rename) and
removed again when the block fails.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from pathlib import Path

__all__ = ["atomic_path", "atomic_dir", "atomic_write_text", "refuse_non_empty"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp"):
    """Yield a temporary file path beside ``path``; it replaces ``path`` when the block succeeds.

    ``suffix`` is the temporary name's ending: give the real one (".npz", ".npy") to writers that append
    their extension otherwise (``np.savez``, ``np.save``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def refuse_non_empty(path: str | os.PathLike, overwrite: bool, what: str = "output folder",
                     hint: str = "use --overwrite", error: type[Exception] = FileExistsError) -> None:
    """Raise ``error`` when ``path`` exists and is a file or a non-empty folder, unless ``overwrite`` (a
    file is refused even then: a folder writer never replaces one). Called before the work, so a taken
    destination fails in a second rather than after the run."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise error(f"{what} {path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise error(f"{what} {path} exists and is not empty ({hint})")


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike):
    """Yield a fresh temporary folder beside ``path``; when the block succeeds it takes ``path``'s place.

    An existing ``path`` is first renamed aside, then the new folder renamed in, then the old one deleted,
    so some complete version exists at every moment. The caller decides beforehand whether replacing an
    existing folder is allowed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private; the result is an ordinary folder
    try:
        yield tmp
        if path.exists():
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
