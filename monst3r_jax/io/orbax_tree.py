"""Restoring an orbax tree into a model's abstract variables, with the shapes checked first.

Shared by the MonST3R, flow and SAM2 loaders: a saved tree whose leaf names or shapes differ from the model
built from the folder's config is refused with one line naming the first offending leaf, and a damaged
folder (orbax / tensorstore raise many exception types) gives one line instead of a deep traceback.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from monst3r_jax.io.torch_pickle import CheckpointError

__all__ = ["check_tree_shapes", "restore_checked"]


def _shapes(tree: Any, prefix: tuple = ()) -> dict[tuple, tuple]:
    if hasattr(tree, "items"):  # dicts and orbax's metadata mappings
        out = {}
        for k, v in tree.items():
            out.update(_shapes(v, prefix + (str(k),)))
        return out
    shape = getattr(tree, "shape", None)  # arrays, ShapeDtypeStructs, orbax array metadata
    return {prefix: tuple(np.shape(tree) if shape is None else shape)}


def check_tree_shapes(have_tree: Any, want_tree: Any, message: str) -> None:
    """One-line CheckpointError ``"{message} (detail)"`` unless both trees have the same leaves and shapes."""
    have, want = _shapes(have_tree), _shapes(want_tree)
    if have == want:
        return
    missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
    wrong = sorted(k for k in set(want) & set(have) if want[k] != have[k])
    detail = (f"missing {'/'.join(missing[0])}" if missing else f"unexpected {'/'.join(extra[0])}" if extra
              else f"shape of {'/'.join(wrong[0])}: saved {have[wrong[0]]}, model needs {want[wrong[0]]}")
    raise CheckpointError(f"{message} ({detail})")


def restore_checked(path: Path, target: Any, mismatch: str, source: str, what: str) -> Any:
    """The orbax tree at ``path`` restored into ``target`` (ShapeDtypeStructs) after `check_tree_shapes`
    (``mismatch`` is its message; ``target`` None: as saved, unchecked); other failures:
    ``"{source}: cannot restore orbax {what} (...)"``."""
    import orbax.checkpoint as ocp

    ckptr = ocp.StandardCheckpointer()
    try:
        if target is None:
            return ckptr.restore(path)
        saved = ckptr.metadata(path)
        check_tree_shapes(getattr(saved, "item_metadata", saved), target, mismatch)
        return ckptr.restore(path, target)
    except CheckpointError:
        raise
    except Exception as e:  # orbax/tensorstore raise many types for damaged folders
        msg = str(e).splitlines()[0] if str(e) else ""
        raise CheckpointError(f"{source}: cannot restore orbax {what} ({type(e).__name__}: {msg})") from None
    finally:
        ckptr.close()
