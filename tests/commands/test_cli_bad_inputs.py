"""Every bad option or input the CLI refuses: one line on stderr naming the flag or file, exit code 2, and
nothing written, moved or deleted on disk. All in-process (each case fails before any model or frame work)."""

from __future__ import annotations

import os
import pathlib

import pytest

from monst3r_jax.cli import main

SMALL = str(pathlib.Path(__file__).resolve().parents[2] / "monst3r_jax" / "assets" / "small_model")
CFG = str(pathlib.Path(__file__).resolve().parents[2] / "configs" / "tiny_test.py")


def _tree(root: pathlib.Path) -> dict:
    """{relative path: (mode, size)} of everything under root (a deleted, moved or new file changes it)."""
    return {str(p.relative_to(root)): (p.stat().st_mode, p.stat().st_size) for p in sorted(root.rglob("*"))}


@pytest.fixture
def world(clip3):
    tmp_path = clip3
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "mine.txt").write_text("the user's file")
    (tmp_path / "afile").write_text("x")
    (tmp_path / "notpython.txt").write_text("epochs: 3, lr: 1e-4\n")
    (tmp_path / "run" / "checkpoints" / "3").mkdir(parents=True)
    (tmp_path / "p.npz").write_bytes(b"")
    davis = tmp_path / "davis" / "DAVIS" / "JPEGImages" / "480p"
    for seq in ("bear", "dog"):
        (davis / seq).mkdir(parents=True)
        (davis / seq / "00000.jpg").write_bytes(b"")
    return tmp_path


def R(*extra, inp="{t}/clip", out="{t}/out"):
    return ["reconstruct", inp, "--weights", SMALL, "--output", out, *extra]


CASES = [  # (id, argv with {t} = the tmp folder, text the one-line error must hold)
    ("num-frames 0", R("--num-frames", "0"), "--num-frames: expected an integer >= 1, got '0'"),
    ("num-frames -3", R("--num-frames", "-3"), "--num-frames: expected an integer >= 1, got '-3'"),
    ("batch-size 0", R("--batch-size", "0"), "--batch-size: expected an integer >= 1"),
    ("batch-size abc", R("--batch-size", "abc"), "--batch-size: expected an integer >= 1, got 'abc'"),
    ("fps -2", R("--fps", "-2"), "--fps: expected a number > 0, got '-2'"),
    ("fps 0", R("--fps", "0"), "--fps: expected a number > 0"),
    ("fps nan", R("--fps", "nan"), "--fps: expected a number > 0"),
    ("niter -1", R("--niter", "-1"), "--niter: expected an integer >= 0"),
    ("missing input", R(inp="{t}/nothere"), "input {t}/nothere does not exist"),
    ("missing weights", ["reconstruct", "{t}/clip", "--weights", "{t}/w.pth", "--output", "{t}/o"],
     "--weights {t}/w.pth: no such file or folder"),
    ("bad scene graph", R("--scene-graph", "zigzag-3"), "--scene-graph zigzag-3: unknown scene_graph"),
    ("output is the input", R("--overwrite", out="{t}/clip"), "--output {t}/clip is the input folder"),
    ("output inside the input", R(out="{t}/clip/out"), "--output {t}/clip/out is inside the input folder"),
    ("output contains the input", R("--overwrite", out="{t}"), "--output {t} contains the input"),
    ("overwrite a foreign folder", R("--overwrite", out="{t}/notes"),
     "--output {t}/notes is not a monst3r-jax output folder (it holds mine.txt)"),
    ("non-empty without overwrite", R(out="{t}/notes"), "{t}/notes exists and is not empty (use --overwrite"),
    ("output is a file", R(out="{t}/afile"), "--output {t}/afile: {t}/afile is a file"),
    ("output parent is a file", R(out="{t}/afile/out"), "--output {t}/afile/out: {t}/afile is a file"),
    ("save-pairs inside output", R("--save-pairs", "{t}/out/p.npz"), "--save-pairs {t}/out/p.npz is inside --output"),
    ("save-pairs exists", R("--save-pairs", "{t}/p.npz"), "--save-pairs {t}/p.npz exists (use --overwrite"),
    ("align window-size 1", ["align", "--pairs", "{t}/p.npz", "--output", "{t}/o", "--window-size", "1"],
     "--window-size: expected an integer >= 2"),
    ("align lr 0", ["align", "--pairs", "{t}/p.npz", "--output", "{t}/o", "--lr", "0"], "--lr: expected a number > 0"),
    ("align missing pairs", ["align", "--pairs", "{t}/no.npz", "--output", "{t}/o"],
     "--pairs {t}/no.npz: no such file"),
    ("align output holds the pairs", ["align", "--pairs", "{t}/p.npz", "--output", "{t}", "--overwrite"],
     "--output {t} contains the pairs file"),
    ("train total_steps=abc", ["train", "--config", CFG, "--workdir", "{t}/w", "--set", "total_steps=abc"],
     "--set total_steps=abc: total_steps expects int, got 'abc'"),
    ("train total_steps=-4", ["train", "--config", CFG, "--workdir", "{t}/w", "--set", "total_steps=-4"],
     "--set total_steps=-4: total_steps must be >= 0"),
    ("train unknown field", ["train", "--config", CFG, "--workdir", "{t}/w", "--set", "nosuch=1"],
     "--set nosuch=1: unknown config field 'nosuch'"),
    ("train config not python", ["train", "--config", "{t}/notpython.txt", "--workdir", "{t}/w"],
     "--config {t}/notpython.txt: not a Python config file (SyntaxError"),
    ("train missing config", ["train", "--config", "{t}/none.py"], "--config {t}/none.py: config file"),
    ("train workdir with checkpoints", ["train", "--config", CFG, "--workdir", "{t}/run"],
     "--workdir {t}/run holds checkpoints (steps 3): pass --resume to continue or --overwrite to start over"),
    ("eval unknown seq",
     ["eval", "--benchmark", "davis", "--data", "{t}/davis", "--output", "{t}/ev", "--seq", "nosuch"],
     "--seq nosuch: no such sequence in {t}/davis (davis); valid: bear, dog"),
    ("eval frames 1", ["eval", "--benchmark", "davis", "--data", "{t}/davis", "--output", "{t}/ev", "--frames", "1"],
     "--frames: expected 0 (all) or an integer >= 2"),
    ("eval output is the data", ["eval", "--benchmark", "davis", "--data", "{t}/davis", "--output", "{t}/davis"],
     "--output {t}/davis is the --data folder"),
    ("eval missing data", ["eval", "--benchmark", "davis", "--data", "{t}/nodata", "--output", "{t}/ev"],
     "--data {t}/nodata: no such folder"),
    ("convert into the source", ["convert", "{t}/notes", "{t}/notes", "--overwrite"],
     "out {t}/notes is the source folder"),
    ("convert over a foreign folder", ["convert", "{t}/p.npz", "{t}/notes", "--overwrite"],
     "out {t}/notes is not a converted checkpoint folder"),
    ("view not an output", ["view", "{t}/notes"], "{t}/notes is not an output folder (no pred_traj.txt)"),
    ("demo bad size", ["demo", "--output", "{t}/d", "--height", "50"], "--height: expected a multiple of 16"),
]


@pytest.mark.parametrize("argv,needle", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_leaves_the_disk_alone(world, capsys, argv, needle):
    t = str(world)
    before = _tree(world)
    code = _main([a.replace("{t}", t) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert needle.replace("{t}", t) in err, err
    assert _tree(world) == before  # nothing created, moved or deleted


def _main(argv) -> int:
    """The exit code of the CLI, whether argparse (SystemExit) or the command (return value) refused."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder (see the /proc case)")
def test_unwritable_output_parent(world, capsys):
    ro = world / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert main(R(inp=str(world / "clip"), out=str(ro / "out"))) == 2
        assert f"folder {ro} is not writable" in capsys.readouterr().err
    finally:
        ro.chmod(0o700)


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux /proc")
@pytest.mark.parametrize("bits_pass", [False, True], ids=["as-is", "permission-bits-pass"])
def test_output_where_not_even_root_can_create_a_folder(world, capsys, monkeypatch, bits_pass):
    """/proc/self takes no new entries for any user, root included; with access() passing (what root with
    CAP_DAC_OVERRIDE gets) the refusal still comes first, from creating a folder there."""
    if bits_pass:
        monkeypatch.setattr(os, "access", lambda *a, **k: True)
    proc = pathlib.Path("/proc/self").resolve()
    before = _tree(world)
    assert main(R(inp=str(world / "clip"), out=str(proc / "out"))) == 2
    err = capsys.readouterr().err
    assert f"folder {proc} is not writable" in err and err.count("\n") == 1, err
    assert _tree(world) == before
