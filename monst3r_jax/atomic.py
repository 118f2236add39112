"""Atomic writes: every file or folder the package produces appears complete or not at all.

A reader (a later ``reconstruct``/``eval`` run resuming from an output folder, a user's script) must never
see a half-written file after a crash, a Ctrl-C or a full disk. Everything is written under a temporary
name in the destination's own folder (same file system, so the final ``os.replace`` is one rename) and
removed again when the block fails. Temporary files and folders are created with the user's umask (as
``open`` would), and the folder swap cannot be split by a Ctrl-C. A run killed outright (SIGKILL, power
loss) can still leave a ``.NAME.tmp-PID-XXXX`` folder: the next `atomic_dir` on NAME removes it.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import threading
import uuid
from pathlib import Path

__all__ = ["atomic_path", "atomic_dir", "atomic_write_text", "refuse_non_empty", "remove_stale_temporaries"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp"):
    """Yield a temporary file path beside ``path``; it replaces ``path`` when the block succeeds.

    ``suffix`` is the temporary name's ending: give the real one (".npz", ".npy") to writers that append
    their extension otherwise (``np.savez``, ``np.save``). The file is created with mode 0o666 & ~umask
    (``tempfile.mkstemp`` would make it 0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex[:12]}{suffix}"
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        yield tmp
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


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the ``.NAME.tmp-*`` / ``.NAME.old-*`` siblings of ``path`` that no live process owns.

    A stale ``.old`` folder whose ``path`` is missing (a run killed inside the swap) is renamed back to
    ``path`` instead: it is the previous complete version. Returns the removed paths."""
    path = Path(path)
    pat = re.compile(rf"^\.{re.escape(path.name)}\.(tmp|old)-(?:(\d+)-)?[0-9a-z_]+$")
    removed = []
    if not path.parent.is_dir():
        return removed
    for p in sorted(path.parent.iterdir()):
        m = pat.match(p.name)
        if not m or not p.is_dir() or (m[2] and int(m[2]) != os.getpid() and _pid_alive(int(m[2]))):
            continue
        if m[1] == "old" and not path.exists():
            os.replace(p, path)
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


@contextlib.contextmanager
def _sigint_deferred():
    """Hold a Ctrl-C (SIGINT) until the block ends, then raise KeyboardInterrupt (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda *a: caught.append(a))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def _make_tmp_dir(path: Path) -> Path:
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(mode=0o777)  # the umask applies, as for any folder the user creates
    return tmp


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike):
    """Yield a fresh temporary folder beside ``path``; when the block succeeds it takes ``path``'s place.

    An existing ``path`` is first renamed aside, then the new folder renamed in, then the old one deleted,
    so some complete version exists at every moment (a Ctrl-C during the swap is held until it is done).
    The caller decides beforehand whether replacing an existing folder is allowed, and must not leave
    writers running on the temporary folder when the block ends (join them first, also on failure)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = None
    try:
        with _sigint_deferred():  # a Ctrl-C between creating the folder and owning it would leave it behind
            tmp = _make_tmp_dir(path)
        yield tmp
        with _sigint_deferred():
            if path.exists():
                old = path.parent / f".{path.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
                os.replace(path, old)
                try:
                    os.replace(tmp, path)
                except BaseException:
                    os.replace(old, path)
                    raise
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            with _sigint_deferred():
                shutil.rmtree(tmp, ignore_errors=True)
        raise
