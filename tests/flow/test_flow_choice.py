"""--flow / --flow-weights: names, one-line errors before anything heavy, the eval protocol's choice, and `align`
running a learned backend (a fake Flax flow) on a pairs file without flows, recorded in the output folder."""

import json

import numpy as np
import pytest

import monst3r_jax.flow
from monst3r_jax.cli import main
from monst3r_jax.commands.flow_args import FLOW_CHOICES
from monst3r_jax.eval.runner import protocol_flow
from monst3r_jax.flow.choice import FLOW_NAMES, check_flow_choice
from monst3r_jax.pipeline import PipelineConfig


def test_names_agree_and_dis_is_default():
    assert FLOW_CHOICES == FLOW_NAMES
    assert PipelineConfig().flow == "dis" and PipelineConfig().flow_weights is None


def test_bad_choices_one_line(tmp_path):
    for args, match in [(("sea-raft", None), "--flow sea-raft needs --flow-weights"),
                        (("raft", str(tmp_path / "none.pth")), "does not exist"),
                        (("dis", str(tmp_path)), "needs --flow sea-raft or --flow raft"),
                        (("farneback", None), "flow must be one of")]:
        with pytest.raises(ValueError, match=match) as e:
            check_flow_choice(*args)
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="needs --flow-weights"):
        PipelineConfig(flow="raft")


def test_reconstruct_refuses_learned_flow_without_weights_before_loading(tmp_path, capsys):
    # the network checkpoint does not exist: the flow error must come first (nothing is loaded)
    rc = main(["reconstruct", str(tmp_path / "clip.mp4"), "--weights", str(tmp_path / "w.pth"), "--output",
               str(tmp_path / "o"), "--flow", "sea-raft"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--flow sea-raft needs --flow-weights" in err[0]
    assert not (tmp_path / "o").exists()


def test_eval_protocol_flow():
    assert protocol_flow("sintel_pose", None, None) == "dis"
    assert protocol_flow("sintel_pose", None, "raft-sintel.pth") == "raft"  # official sintel_ckpt=True
    assert protocol_flow("sintel_depth", None, "w.pth") == "raft"
    assert protocol_flow("tum_pose", None, "w.pth") == "sea-raft"
    assert protocol_flow("tum_pose", "raft", "w.pth") == "raft"


def _pairs_file(path, n=3, h=32, w=48):
    from monst3r_jax.align.graph import make_pairs
    from monst3r_jax.align.pairs_io import PairsData, save_pairs
    from monst3r_jax.simulate import simulate_pair_predictions

    rng = np.random.default_rng(0)
    depth = np.full((n, h, w), 2.0) + rng.uniform(0, 0.5, (1, h, w))
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = 0.05 * np.arange(n)
    K = np.array([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]])
    edges = make_pairs(n, "complete", symmetrize=True)
    sim = simulate_pair_predictions(depth, c2w, K, edges, seed=0)
    images = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    # stored (all-static) masks: the self-mask stages (PairViewer, votes; tests/align/test_api_flow.py) are not
    # under test here and were ~60% of this run's compile time; the flow term still needs the learned flows
    masks = np.zeros((n, h, w), bool)
    save_pairs(path, PairsData(edges=np.asarray(edges, np.int32), images=images, dynamic_masks=masks, **sim))


@pytest.mark.slow  # the whole alignment compiles (~130 s at load 20 on 2 cores)
def test_align_runs_learned_flow_and_records_it(tmp_path, monkeypatch):
    import jax
    import jax.numpy as jnp
    from test_flow_raft_backend import _FakeFlow

    model = _FakeFlow()
    variables = model.init(jax.random.key(0), jnp.zeros((1, 32, 48, 3)), jnp.zeros((1, 32, 48, 3)), iters=1)
    calls = []

    def fake_load(source, dtype="float32"):
        calls.append((source, dtype))
        return model, variables

    monkeypatch.setattr(monst3r_jax.flow, "load_flow_model", fake_load, raising=False)
    pairs = tmp_path / "pairs.npz"
    _pairs_file(pairs)
    weights = tmp_path / "raft.pth"
    weights.write_bytes(b"x")
    out = tmp_path / "out"
    assert main(["align", "--pairs", str(pairs), "--output", str(out), "--solver", "adam", "--niter", "4",
                 "--flow", "raft", "--flow-weights", str(weights)]) == 0
    assert calls == [(str(weights), "float32")]
    meta = json.loads((out / "monst3r_output.json").read_text())  # the marker carries rec.meta
    assert meta["flow"].startswith("raft (") and str(weights) in meta["flow"]
    assert np.isfinite(np.loadtxt(out / "pred_traj.txt")).all()


def test_wrong_network_for_the_flow_name(shared):
    from monst3r_jax.flow.choice import make_flow_backend

    path = shared("fixtures", "flow", "sea_raft_tiny", "checkpoint.pth")
    with pytest.raises(ValueError, match="holds a sea_raft network, not raft") as e:
        make_flow_backend("raft", path)
    assert "\n" not in str(e.value)
    backend = make_flow_backend("sea-raft", path, progress=False)
    assert backend.iters == 20 and backend.batch_size == 12
