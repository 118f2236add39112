"""Test helper: write a state_dict as a torch ``.pt`` in the released SAM2 layout ({'model': state_dict}),
torch-free, with the opcode builders of tests/io/pth_writer.py."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parents[1] / "io"))
from pth_writer import dictionary, pickle_of, tensor, text, write_pth  # noqa: E402

_STORAGE = {np.dtype(np.float32): "FloatStorage", np.dtype(np.int64): "LongStorage"}


def write_sam2_pt(path: Path, state_dict: dict[str, np.ndarray], wrap: bool = True) -> Path:
    """``torch.save({'model': state_dict}, path)`` (``wrap=False``: the bare state_dict)."""
    pairs, storages = [], {}
    for i, (name, arr) in enumerate(state_dict.items()):
        a = np.ascontiguousarray(arr)
        stride = tuple(int(s // a.itemsize) for s in a.strides) if a.ndim else ()
        pairs.append((text(name), tensor(_STORAGE[a.dtype], str(i), a.size, 0, a.shape, stride)))
        storages[str(i)] = a
    obj = dictionary(pairs)
    if wrap:
        obj = dictionary([(text("model"), obj)])
    return write_pth(path, pickle_of(obj), storages)
