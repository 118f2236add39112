"""The known-input flags (--masks, --focal / --intrinsics, --poses): every bad value is one line naming the flag,
exit 2, before the weights load, nothing written. In-process; the frames are tiny."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from monst3r_jax.cli import main
from monst3r_jax.commands.known_args import frame_focal_scale

SMALL = str(pathlib.Path(__file__).resolve().parents[2] / "monst3r_jax" / "assets" / "small_model")
POSE = "0 0 0 0 1 0 0 0\n"  # t x y z qw qx qy qz: identity


@pytest.fixture
def world(clip3):
    tmp_path = clip3
    (tmp_path / "m2").mkdir()
    for i in range(2):
        np.save(tmp_path / "m2" / f"{i}.npy", np.zeros((64, 96)))
    files = {"k2.txt": "500 0 48 0 500 32 0 0 1\n" * 2, "kbad.txt": "500 0 48 0 abc 32 0 0 1\n",
             "kneg.txt": "-5 0 48 0 -5 32 0 0 1\n", "knan.txt": "nan 0 48 0 500 32 0 0 1\n",
             "p2.txt": POSE * 2, "pnan.txt": POSE * 2 + "2 nan 0 0 1 0 0 0\n",
             "pzero.txt": POSE * 2 + "2 0 0 0 0 0 0 0\n", "pshort.txt": "0 0 0 0 1 0 0\n"}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    return tmp_path


def R(*extra):
    return ["reconstruct", "{t}/clip", "--weights", SMALL, "--output", "{t}/out", *extra]


CASES = [  # (id, argv with {t} = the tmp folder, text the one-line error must hold)
    ("masks count", R("--masks", "{t}/m2"), "--masks {t}/m2: 2 mask files (.png, .npy) for 3 frames"),
    ("masks missing", R("--masks", "{t}/nope"), "--masks {t}/nope: no such folder"),
    ("focal 0", R("--focal", "0"), "--focal: expected a number > 0"),
    ("focal -1", R("--focal", "-1"), "--focal: expected a number > 0"),
    ("focal nan", R("--focal", "nan"), "--focal: expected a number > 0"),
    ("focal and intrinsics", R("--focal", "5", "--intrinsics", "{t}/k2.txt"), "not allowed with argument"),
    ("intrinsics count", R("--intrinsics", "{t}/k2.txt"), "--intrinsics {t}/k2.txt: 2 intrinsics for 3 frames"),
    ("intrinsics text", R("--intrinsics", "{t}/kbad.txt"), "--intrinsics {t}/kbad.txt: could not convert"),
    ("intrinsics f<0", R("--intrinsics", "{t}/kneg.txt"), "known focal must be finite and > 0"),
    ("intrinsics nan", R("--intrinsics", "{t}/knan.txt"), "--intrinsics {t}/knan.txt: non-finite values"),
    ("intrinsics missing", R("--intrinsics", "{t}/nope.txt"), "--intrinsics {t}/nope.txt: no such file"),
    ("poses count", R("--poses", "{t}/p2.txt"), "--poses {t}/p2.txt: 2 poses for 3 frames"),
    ("poses nan", R("--poses", "{t}/pnan.txt"), "--poses {t}/pnan.txt"),
    ("poses zero quaternion", R("--poses", "{t}/pzero.txt"), "zero or non-finite quaternion"),
    ("poses 7 values", R("--poses", "{t}/pshort.txt"), "expected 8 values"),
    ("poses missing", R("--poses", "{t}/nope.txt"), "--poses {t}/nope.txt: no such file"),
    ("feedforward", R("--mode", "feedforward", "--focal", "500"), "--focal needs --mode optimize"),
    ("align prev-output", ["align", "--pairs", "{t}/p2.txt", "--output", "{t}/out", "--prev-output", "{t}", "--focal",
                           "5"], "cannot be combined with --prev-output"),
]


@pytest.mark.parametrize("argv, needle", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_known_input_is_one_line_exit_2(world, capsys, argv, needle):
    t = str(world)
    before = sorted(p.name for p in world.rglob("*"))
    try:
        code = main([a.replace("{t}", t) for a in argv])
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert needle.replace("{t}", t) in err, err
    assert sorted(p.name for p in world.rglob("*")) == before


def test_focal_scale_follows_the_frames_resize():
    assert frame_focal_scale((1024, 768), 512) == 0.5  # long side 1024 -> 512
    assert frame_focal_scale((640, 480), 224) == round(224 * 4 / 3) / 640  # long side to 299, then the crop


@pytest.mark.parametrize("window", [[], ["--window-wise", "--window-size", "2"]], ids=["global", "window-wise"])
def test_align_passes_the_known_inputs_to_global_align(tmp_path, monkeypatch, window):
    from monst3r_jax.align import api
    from monst3r_jax.align.pairs_io import PairsData, save_pairs
    from monst3r_jax.io.trajectory_files import write_tum

    n, h, w = 3, 4, 6
    rng = np.random.default_rng(0)
    edges = np.array([(i, j) for i in range(n) for j in range(n) if i != j], np.int32)
    e = len(edges)
    pairs = PairsData(edges=edges, pts1=rng.random((e, h, w, 3), np.float32) + 1, conf1=np.ones((e, h, w), np.float32),
                      pts2=rng.random((e, h, w, 3), np.float32) + 1, conf2=np.ones((e, h, w), np.float32),
                      images=np.zeros((n, h, w, 3), np.uint8))
    save_pairs(tmp_path / "p.npz", pairs)
    (tmp_path / "m").mkdir()
    masks = rng.random((n, h, w)) > 0.5
    for i in range(n):
        np.save(tmp_path / "m" / f"{i}.npy", masks[i])
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = np.arange(n)
    write_tum(tmp_path / "traj.txt", c2w)
    (tmp_path / "k.txt").write_text("7 0 3 0 9 2 0 0 1\n")
    seen = {}

    def fake(pairs, cfg, **kw):
        seen.update(kw, cfg=cfg)
        raise SystemExit(0)

    monkeypatch.setattr(api, "global_align", fake)
    with pytest.raises(SystemExit):
        main(["align", "--pairs", str(tmp_path / "p.npz"), "--output", str(tmp_path / "out"), "--flow-loss-weight",
              "0", "--masks", str(tmp_path / "m"), "--intrinsics", str(tmp_path / "k.txt"),
              "--poses", str(tmp_path / "traj.txt"), *window])
    assert seen["cfg"].window_wise == bool(window)
    np.testing.assert_array_equal(seen["dynamic_masks"], masks)
    np.testing.assert_array_equal(seen["known_focal"], np.full(n, 8.0))  # (fx + fy) / 2, one K for all frames
    np.testing.assert_allclose(seen["known_c2w"], c2w, atol=1e-12)
