"""monst3r_jax.sam2.config: named variants, the yaml reader (the fixture's config.yaml), refused yaml files."""

from __future__ import annotations

import pytest

from monst3r_jax.sam2.config import SAM2Config
from monst3r_jax.sam2.yaml_config import config_from_yaml, sam2_config


def test_tiny_variant_is_the_fixture_yaml(shared):
    path = shared("fixtures", "sam2", "tiny", "config.yaml")
    assert sam2_config(str(path)) == sam2_config("tiny")


def test_variants_and_round_trip():
    large = sam2_config("sam2.1_hiera_l")
    assert sam2_config("hiera_l") is large and large.validate() is large
    assert large.trunk.channel_list == (1152, 576, 288, 144) and (large.hidden_dim, large.mem_dim) == (256, 64)
    blocks = large.trunk.blocks()
    assert len(blocks) == 48 and [i for i, b in enumerate(blocks) if b[4]] == [2, 8, 44]
    assert [i for i, b in enumerate(blocks) if b[3] == 0] == [23, 33, 43]
    # the window lags a block: the first block of stage 3 still uses stage 2's window 4
    assert blocks[8][3] == 4 and blocks[9][3] == 16 and blocks[44][3] == 16 and blocks[45][3] == 8
    for cfg in (large, sam2_config("tiny")):
        assert SAM2Config.from_dict(cfg.to_dict()) == cfg


@pytest.fixture(scope="module")
def tiny_yaml(request):
    from conftest import shared_path

    return shared_path("fixtures", "sam2", "tiny", "config.yaml").read_text()


@pytest.mark.parametrize("edit, needle", [
    (lambda s: s.replace("scalp: 1", "scalp: 1\n    colour: red"), "unknown key model.image_encoder.colour"),
    (lambda s: s.replace("  memory_attention:", "  memory_attn:"), "missing section model.memory_attention"),
    (lambda s: s.replace("hieradet.Hiera", "vit.ViT"), "trunk._target_"),
    (lambda s: s.replace("normalize: true", "normalize: false"), "normalize must be True"),
    (lambda s: s.replace("d_model: 32", "d_model: 32.5"), "d_model = 32.5 is not of type int"),
    (lambda s: s.replace("[128, 64, 32, 16]", "[256, 64, 32, 16]"), "backbone_channel_list"),
    (lambda s: s.replace("image_size: 256", "image_size: 250"), "image_size 250"),
    (lambda s: s.replace("model:", "network:"), "no 'model:' section"),
    (lambda s: s + "  : [\n", "invalid yaml"),
])
def test_bad_yaml(tmp_path, tiny_yaml, edit, needle):
    p = tmp_path / "bad.yaml"
    text = edit(tiny_yaml)
    assert text != tiny_yaml
    p.write_text(text)
    with pytest.raises(ValueError) as e:
        config_from_yaml(p)
    msg = str(e.value)
    assert needle in msg and str(p) in msg and "\n" not in msg


def test_unknown_names(tmp_path):
    with pytest.raises(ValueError, match="unknown SAM2 config 'hiera_xl'"):
        sam2_config("hiera_xl")
    with pytest.raises(ValueError, match="cannot read"):
        sam2_config(tmp_path / "absent.yaml")
