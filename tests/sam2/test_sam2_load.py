"""monst3r_jax.sam2.load: the released .pt layout (written torch-free), orbax round trip, one-line errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from pt_writer import write_sam2_pt  # noqa: E402

from monst3r_jax.io.torch_pickle import CheckpointError, load_torch_file  # noqa: E402
from monst3r_jax.sam2.keys_encoder import encoder_spec  # noqa: E402
from monst3r_jax.sam2.load import state_dict_to_variables, variables_to_state_dict  # noqa: E402
from monst3r_jax.sam2.yaml_config import sam2_config  # noqa: E402


@pytest.fixture(scope="module")
def tiny_pt(request):
    from conftest import shared_path

    return shared_path("fixtures", "sam2", "tiny", "checkpoint.pt")


@pytest.fixture(scope="module")
def tiny_sd(tiny_pt):
    return load_torch_file(tiny_pt)["model"]


def _encoder(sd, cfg="tiny", source="ckpt"):
    return state_dict_to_variables(sd, encoder_spec(sam2_config(cfg)), source, prefix="image_encoder.")


def test_encoder_round_trip_and_written_layout(tmp_path, tiny_sd):
    enc = {k: v for k, v in tiny_sd.items() if k.startswith("image_encoder.")}
    back = variables_to_state_dict(_encoder(tiny_sd), encoder_spec(sam2_config("tiny")))
    assert back.keys() == enc.keys() and all(np.array_equal(back[k], enc[k]) for k in enc)
    # our own writer's {'model': state_dict} reads back identically (the layout the released .pt has)
    again = load_torch_file(write_sam2_pt(tmp_path / "w.pt", tiny_sd))
    assert list(again) == ["model"] and all(np.array_equal(again["model"][k], tiny_sd[k]) for k in tiny_sd)


def _drop(sd):
    sd.pop("image_encoder.trunk.blocks.1.proj.weight")


def _extra(sd):
    sd["image_encoder.trunk.blocks.1.extra"] = np.zeros(3, np.float32)


def _reshape(sd):
    sd["image_encoder.neck.convs.0.conv.weight"] = np.zeros((32, 128, 3, 3), np.float32)


def _not_tensor(sd):
    sd["image_encoder.trunk.pos_embed"] = np.zeros((1, 16, 7, 7), np.int64)


def _other_network(sd):
    for k in list(sd):
        sd["enc_blocks." + k.split(".", 2)[-1]] = sd.pop(k)


@pytest.mark.parametrize("edit, cfg, needle", [
    (_drop, "tiny", "missing key image_encoder.trunk.blocks.1.proj.weight"),
    (_extra, "tiny", "unexpected key image_encoder.trunk.blocks.1.extra"),
    (_reshape, "tiny", "image_encoder.neck.convs.0.conv.weight has shape (32, 128, 3, 3), the config needs "
                       "(32, 128, 1, 1)"),
    (_not_tensor, "tiny", "image_encoder.trunk.pos_embed is not a float tensor"),
    (_other_network, "tiny", "not a SAM2 checkpoint"),
    (None, "sam2.1_hiera_l", "image_encoder.trunk.pos_embed has shape (1, 16, 7, 7), the config needs (1, 144, 7, 7)"),
])
def test_bad_state_dicts(tiny_sd, edit, cfg, needle):
    sd = dict(tiny_sd)
    if edit is not None:
        edit(sd)
    with pytest.raises(CheckpointError) as e:
        _encoder(sd, cfg, "my.pt")
    msg = str(e.value)
    assert needle in msg and msg.startswith("my.pt: ") and "\n" not in msg


def test_bad_files(tmp_path, tiny_pt):
    from monst3r_jax.sam2.load import load_sam2

    cut = tmp_path / "cut.pt"
    cut.write_bytes(tiny_pt.read_bytes()[: tiny_pt.stat().st_size // 2])
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    for path, needle in ((cut, "truncated or corrupt"), (empty, "file is empty"), (tmp_path / "no.pt", "no such")):
        with pytest.raises(CheckpointError, match=needle):
            load_sam2(path, "tiny")
    with pytest.raises(CheckpointError, match="unknown SAM2 config 'nano'"):
        load_sam2(tiny_pt, "nano")
    odd = write_sam2_pt(tmp_path / "list.pt", {}, wrap=False)
    with pytest.raises(CheckpointError, match="not a SAM2 checkpoint"):
        load_sam2(odd, "tiny")


# ---- the whole model (needs the video side: monst3r_jax.sam2.model / keys_video) ----------------------------
@pytest.fixture(scope="module")
def full(tiny_pt):
    pytest.importorskip("monst3r_jax.sam2.model")
    from sam2_video_common import tiny_model

    return tiny_model(tiny_pt.parent)[:2]  # load_sam2(tiny_pt, "tiny"), shared with the video tests


def test_full_load_matches_encoder_conversion(full, tiny_sd, tmp_path):
    from monst3r_jax.sam2.load import full_spec, load_sam2

    model, variables = full
    enc = _encoder(tiny_sd)
    np.testing.assert_array_equal(variables["params"]["image_encoder"]["trunk"]["pos_embed"],
                                  enc["params"]["image_encoder"]["trunk"]["pos_embed"])
    back = variables_to_state_dict(variables, full_spec(model.cfg))
    assert back.keys() == tiny_sd.keys() and all(np.array_equal(back[k], tiny_sd[k]) for k in tiny_sd)
    # a bare state_dict (no 'model' wrapper) loads the same
    _, v2 = load_sam2(write_sam2_pt(tmp_path / "bare.pt", tiny_sd, wrap=False), "tiny")
    np.testing.assert_array_equal(v2["params"]["no_obj_ptr"], variables["params"]["no_obj_ptr"])


def test_orbax_round_trip(full, tmp_path):
    import jax

    from monst3r_jax.sam2.load import CONFIG_FILE, load_sam2, save_sam2

    model, variables = full
    dest = save_sam2(tmp_path / "ckpt", model, variables)
    assert json.loads((dest / CONFIG_FILE).read_text())["image_size"] == 256
    model2, v2 = load_sam2(dest)
    assert model2.cfg == model.cfg
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(a, b), variables, v2))
    with pytest.raises(CheckpointError, match="not empty"):
        save_sam2(dest, model, variables)
    (dest / CONFIG_FILE).write_text("{")
    with pytest.raises(CheckpointError, match="invalid SAM2 config"):
        load_sam2(dest)
    with pytest.raises(CheckpointError, match="not a SAM2 orbax folder"):
        load_sam2(tmp_path)


def test_hiera_large_whole_model_keys(full, shared):
    """SAM2(hiera-large) built abstractly (jax.eval_shape) has exactly the released keys and shapes."""
    from monst3r_jax.sam2.keys_encoder import to_flax
    from monst3r_jax.sam2.load import _flatten, abstract_variables, full_spec

    ref = json.loads(shared("fixtures", "sam2", "sam2.1_hiera_large_params.json").read_text())
    cfg = sam2_config("sam2.1_hiera_l")
    spec = full_spec(cfg)
    assert {k: v[0] for k, v in spec.items()} == {k["key"]: tuple(k["shape"]) for k in ref["keys"]}
    model = type(full[0])(cfg)
    have = {k: tuple(v.shape) for k, v in _flatten(abstract_variables(model)).items()}
    assert have == {path: to_flax(kind, np.zeros(shape, np.float32)).shape for shape, kind, path in spec.values()}
