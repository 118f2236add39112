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
