"""Shared inputs of the CLI tests."""

from __future__ import annotations

import numpy as np
import PIL.Image
import pytest


@pytest.fixture
def clip3(tmp_path):
    """tmp_path/clip: three 64x96 grey PNG frames (000.png .. 002.png, values 0, 40, 80); returns tmp_path."""
    clip = tmp_path / "clip"
    clip.mkdir()
    for i in range(3):
        PIL.Image.fromarray(np.full((64, 96, 3), 40 * i, np.uint8)).save(clip / f"{i:03d}.png")
    return tmp_path
