"""monst3r_jax.atomic: outputs appear complete or not at all; failures leave the previous version and no debris."""

from __future__ import annotations

import numpy as np
import pytest

from monst3r_jax.atomic import atomic_dir, atomic_path, atomic_write_text


def test_atomic_path_replaces_on_success_and_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "sub" / "arr.npz"
    with atomic_path(target, suffix=".npz") as tmp:
        assert tmp.parent == target.parent and not target.exists()
        np.savez(tmp, x=np.arange(5))
    np.testing.assert_array_equal(np.load(target)["x"], np.arange(5))
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(target, suffix=".npz") as tmp:
            np.savez(tmp, x=np.zeros(3))
            raise RuntimeError("disk full")
    np.testing.assert_array_equal(np.load(target)["x"], np.arange(5))  # the previous version is intact
    assert sorted(p.name for p in target.parent.iterdir()) == ["arr.npz"]  # no temporary left behind


def test_atomic_write_text_round_trip(tmp_path):
    atomic_write_text(tmp_path / "a.txt", "héllo\n")
    assert (tmp_path / "a.txt").read_text(encoding="utf-8") == "héllo\n"


def test_atomic_dir_swaps_in_the_new_folder_and_keeps_the_old_one_on_failure(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        (tmp / "v.txt").write_text("1")
    assert (out / "v.txt").read_text() == "1" and (out.stat().st_mode & 0o777) == 0o755
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(out) as tmp:
            (tmp / "v.txt").write_text("2")
            raise KeyboardInterrupt
    assert (out / "v.txt").read_text() == "1"
    with atomic_dir(out) as tmp:
        (tmp / "w.txt").write_text("3")
    assert sorted(p.name for p in out.iterdir()) == ["w.txt"]  # replaced as a whole, not merged
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # the old version and temporaries are gone


def test_refuse_non_empty(tmp_path):
    from monst3r_jax.atomic import refuse_non_empty

    refuse_non_empty(tmp_path / "missing", overwrite=False)  # a new folder: fine
    (tmp_path / "empty").mkdir()
    refuse_non_empty(tmp_path / "empty", overwrite=False)
    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("x")
    with pytest.raises(FileExistsError, match=f"output folder {full} exists and is not empty \\(use --overwrite\\)"):
        refuse_non_empty(full, overwrite=False)
    refuse_non_empty(full, overwrite=True)
    f = tmp_path / "file"
    f.write_text("x")
    for overwrite in (False, True):  # a folder writer never replaces a file
        with pytest.raises(KeyError, match="is not a folder"):
            refuse_non_empty(f, overwrite, what="checkpoint folder", error=KeyError)


def test_temporaries_follow_the_umask(tmp_path):
    import os

    old = os.umask(0o027)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")  # tempfile.mkstemp would give 0600
        with atomic_dir(tmp_path / "d") as tmp:
            (tmp / "f").write_text("y")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o750


def test_stale_temporaries_are_removed_and_a_lost_swap_restored(tmp_path):
    from monst3r_jax.atomic import remove_stale_temporaries

    out = tmp_path / "out"
    dead = tmp_path / ".out.tmp-999999999-abcd1234"  # no such pid
    legacy = tmp_path / ".out.tmp-k2j3h4"  # from before the pid was in the name
    alive = tmp_path / f".out.tmp-{__import__('os').getppid()}-abcd1234"  # a live process's: kept
    other = tmp_path / ".other.tmp-999999999-abcd1234"  # another output's: not ours to remove
    for d in (dead, legacy, alive, other):
        d.mkdir()
        (d / "x").write_text("x")
    old = tmp_path / ".out.old-999999999-abcd1234"  # killed between the two renames: the previous version
    old.mkdir()
    (old / "v.txt").write_text("previous")
    assert sorted(p.name for p in remove_stale_temporaries(out)) == sorted([dead.name, legacy.name])
    assert (out / "v.txt").read_text() == "previous" and alive.exists() and other.exists() and not old.exists()
    with atomic_dir(out) as tmp:  # the next write removes stale ones too
        (tmp / "v.txt").write_text("new")
    assert (out / "v.txt").read_text() == "new"


def test_output_writers_stop_before_the_temporary_folder_is_removed(tmp_path, monkeypatch):
    """A failing writer: the others finish before atomic_dir removes the folder, so none re-creates it."""
    import threading
    import time

    from monst3r_jax import outputs

    started = threading.Event()

    def slow(tmp):
        started.set()
        time.sleep(0.3)
        atomic_write_text(tmp / "late.txt", "x")  # mkdir(parents=True) would re-create a removed tmp

    def fail(tmp):
        started.wait()
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(tmp_path / "out") as tmp:
            outputs._run_writers(tmp, (slow, fail))
    time.sleep(0.4)
    assert list(tmp_path.iterdir()) == []
