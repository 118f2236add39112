"""Flow checkpoints: every fixture layout, the real-size key lists, orbax round trip, convert, bad input."""

from __future__ import annotations

import argparse
import json
import shutil
import zipfile

import jax
import numpy as np
import pytest
from conftest import shared_path

from monst3r_jax.flow import flow_variant, init_flow_model, load_flow_model, save_flow_model
from monst3r_jax.flow.flow_load import (
    infer_flow_config,
    is_flow_checkpoint,
    read_flow_state_dict,
    torch_state_dict,
    variables_from_state_dict,
)
from monst3r_jax.io.torch_pickle import CheckpointError


def _flow(*parts):
    return shared_path("fixtures", "flow", *parts)


def _assert_same_tree(a, b):
    fa, fb = jax.tree_util.tree_flatten_with_path(a)[0], jax.tree_util.tree_flatten_with_path(b)[0]
    assert [k for k, _ in fa] == [k for k, _ in fb]
    for (k, x), (_, y) in zip(fa, fb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=str(k))


@pytest.fixture(scope="module")
def sea_ref():
    return load_flow_model(_flow("sea_raft_tiny", "checkpoint.pth"))


@pytest.mark.parametrize("variant, layout", [("sea_raft_tiny", "checkpoint_module_prefix.pth"),
                                             ("sea_raft_tiny", "hf"), ("raft_v1", "checkpoint_noprefix.pth")])
def test_every_fixture_layout_loads_the_same_variables(variant, layout, sea_ref):
    # checkpoint.pth of each variant is the one the forward tests run; the other layouts must give the same tree
    ref = sea_ref if variant == "sea_raft_tiny" else load_flow_model(_flow(variant, "checkpoint.pth"))
    got = load_flow_model(_flow(variant, layout))
    assert got[0].config == ref[0].config
    _assert_same_tree(got[1], ref[1])
    assert is_flow_checkpoint(_flow(variant, layout))


@pytest.mark.parametrize("name, json_name, section", [("sea_raft_m", "sea_raft_M_params.json", None),
                                                      ("raft_v1", "raft_v1_params.json", "standard"),
                                                      ("raft_v1_small", "raft_v1_params.json", "small")])
def test_real_size_configs_have_exactly_the_official_keys_and_shapes(name, json_name, section):
    doc = json.loads(_flow(json_name).read_text())
    doc = doc[section] if section else doc
    want = {e["key"]: tuple(e["shape"]) for e in doc["entries"]}
    model, variables = init_flow_model(flow_variant(name))
    sd = torch_state_dict(model, variables)  # with alias keys and BatchNorm counters, as torch saves them
    assert {k: v.shape for k, v in sd.items()} == want
    for e in doc["entries"]:
        if e.get("alias_of"):
            assert sd[e["key"]] is sd[e["alias_of"]]
    assert sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"])) == doc["param_count"]
    assert infer_flow_config(sd) == model.config
    _assert_same_tree(variables_from_state_dict(model, sd), variables)


def test_orbax_round_trip_and_convert(tmp_path, sea_ref, capsys):
    from monst3r_jax.commands import convert

    model, variables = sea_ref
    dest = save_flow_model(tmp_path / "o", model, variables)
    m2, v2 = load_flow_model(dest)
    assert m2.config == model.config and is_flow_checkpoint(dest)
    _assert_same_tree(v2, variables)
    with pytest.raises(CheckpointError, match="not empty"):
        save_flow_model(dest, model, variables)
    save_flow_model(dest, model, variables, overwrite=True)
    assert load_flow_model(dest, dtype="bfloat16")[0].config.dtype == "bfloat16"
    args = argparse.Namespace(source=str(_flow("sea_raft_tiny", "checkpoint_module_prefix.pth")),
                              out=str(tmp_path / "c"), overwrite=False, eval_mode=False)
    assert convert.run(args) == 0
    assert "sea_raft" in capsys.readouterr().out
    _assert_same_tree(load_flow_model(tmp_path / "c")[1], variables)


def _zip_pickle(path, pkl: bytes):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", pkl)
        zf.writestr("archive/version", "3\n")
    return path


def _bad_source(kind, tmp_path):
    """-> (source, config, expected message fragment)."""
    from safetensors.numpy import save_file

    ck = _flow("sea_raft_tiny", "checkpoint.pth")
    if kind == "truncated":
        p = tmp_path / "t.pth"
        p.write_bytes(ck.read_bytes()[: ck.stat().st_size // 2])
        return p, None, "truncated or corrupt"
    if kind == "malicious":
        return _zip_pickle(tmp_path / "m.pth", b"\x80\x02cos\nsystem\nX\x04\x00\x00\x00true\x85R."), None, \
            "refusing to load global 'os.system'"
    if kind == "monst3r":
        return shared_path("fixtures", "model", "tiny_linear", "checkpoint.pth"), None, "not a SEA-RAFT or RAFT v1"
    if kind == "missing_file":
        return tmp_path / "nope.pth", None, "no such file"
    sd = dict(read_flow_state_dict(ck))
    if kind == "wrong_shape":
        sd["update_block.refine.1.gamma"] = np.zeros(7, np.float32)
        msg = "key 'update_block.refine.1.gamma' has shape (7,), the model needs (96,)"
    elif kind == "unknown_key":
        sd["extra.weight"] = np.zeros(3, np.float32)
        msg = "unexpected key 'extra.weight' (3,)"
    elif kind == "missing_key":
        del sd["fnet.layer3.5.conv2.bias"]
        msg = "missing key 'fnet.layer3.5.conv2.bias' (expected shape (32,)"
    elif kind == "config_mismatch":
        return ck, {"dim": 64, "radius": 3}, "config says dim=64 but the tensors say 32"
    p = tmp_path / "s.safetensors"
    save_file({k: np.ascontiguousarray(v) for k, v in sd.items()}, str(p))
    return p, None, msg


@pytest.mark.parametrize("kind", ["truncated", "malicious", "monst3r", "missing_file", "wrong_shape",
                                  "unknown_key", "missing_key", "config_mismatch"])
def test_bad_checkpoint_one_line_error(kind, tmp_path):
    source, config, msg = _bad_source(kind, tmp_path)
    with pytest.raises(CheckpointError) as e:
        load_flow_model(source, config=config)
    assert msg in str(e.value) and "\n" not in str(e.value)


def test_orbax_folder_of_another_config_is_refused(tmp_path, sea_ref):
    dest = save_flow_model(tmp_path / "o", *sea_ref)
    cfg = json.loads((dest / "flow_config.json").read_text())
    (dest / "flow_config.json").write_text(json.dumps({**cfg, "dim": 48}))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_flow_model(dest)
    shutil.rmtree(dest / "variables")
    with pytest.raises(CheckpointError, match="cannot restore|do not fit"):
        load_flow_model(dest)


@pytest.fixture(scope="module")
def small_models():
    return [init_flow_model(flow_variant(n)) for n in ("sea_raft_tiny", "raft_v1_small")]


@pytest.mark.parametrize("shape1, shape2, iters, msg", [
    ((1, 128, 128, 3), (1, 128, 136, 3), 2, "same shape"),
    ((1, 128, 128, 4), (1, 128, 128, 4), 2, "(B, H, W, 3) RGB"),
    ((128, 128, 3), (128, 128, 3), 2, "(B, H, W, 3) RGB"),
    ((1, 120, 200, 3), (1, 120, 200, 3), 2, "too small"),
    ((1, 128, 128, 3), (1, 128, 128, 3), -1, "iters must be an int"),
    ((1, 128, 128, 3), (1, 128, 128, 3), 2.0, "iters must be an int"),
])
def test_bad_images_raise_one_line_value_error(small_models, shape1, shape2, iters, msg):
    for model, variables in small_models:
        with pytest.raises(ValueError) as e:
            model.apply(variables, np.zeros(shape1, np.float32), np.zeros(shape2, np.float32), iters=iters)
        assert msg in str(e.value) and "\n" not in str(e.value)
