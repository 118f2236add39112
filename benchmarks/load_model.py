"""Memory of ``load_model`` on the full-size MonST3R checkpoint (random weights), each run in a fresh process.

    python benchmarks/load_model.py                    # writes the random .pth once (2.3 GB), then measures
    python benchmarks/load_model.py --runs 3 --pth /tmp/x.pth
    python benchmarks/load_model.py --pair 288x512     # then one symmetrized pair at 288x512, as reconstruct runs it

The checkpoint is written the way ``torch.save`` lays out the official file (zip of ``data.pkl`` + one stored,
64-byte aligned record per storage; ``{'model': state_dict, 'args': Namespace(model=...)}``; the
``layer_rn.k`` aliases sharing their storage), from the key list of
``../shared/fixtures/model/full_size_params.json``, without torch. Reported per run: peak RSS of the process
(``ru_maxrss``; the interpreter with numpy, jax and flax imported is the baseline, printed too), the RSS left after
``load_model`` returns, the parameter bytes, and the wall time. ``--pair HxW`` then runs one symmetrized pair
(both orders, batch 2) of random frames through ``pairwise_inference`` as ``reconstruct`` does and reports the
process peak after it and the pair's wall time (compile included): the issue's "load_model + one 512x288 pair"
figure, against the official PyTorch 4.8 GB for the same. Compare two trees by running the script with
``PYTHONPATH`` pointing at each.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pickle
import subprocess
import sys
import tempfile
import types
import zipfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FULL_SIZE = HERE.parent.parent / "shared" / "fixtures" / "model" / "full_size_params.json"


def _fake_torch():
    """Just enough of a 'torch' module for pickle to name the globals torch.save writes."""
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")

    class FloatStorage:
        pass

    FloatStorage.__module__, FloatStorage.__qualname__ = "torch", "FloatStorage"
    FloatStorage.__name__ = "FloatStorage"
    torch.FloatStorage = FloatStorage

    def _rebuild_tensor_v2(*args):
        raise RuntimeError("writer stand-in")

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    torch._utils = utils
    sys.modules.setdefault("torch", torch)
    sys.modules.setdefault("torch._utils", utils)
    return FloatStorage, _rebuild_tensor_v2


class _Ref:
    def __init__(self, key: str, numel: int):
        self.key, self.numel = key, numel


class _Tensor:
    def __init__(self, ref: _Ref, shape: tuple, rebuild):
        self.ref, self.shape, self.rebuild = ref, shape, rebuild

    def __reduce__(self):
        stride, acc = [], 1
        for n in reversed(self.shape):
            stride.insert(0, acc)
            acc *= n
        return self.rebuild, (self.ref, 0, tuple(self.shape), tuple(stride), False, collections.OrderedDict())


def _aligned_member(zf: zipfile.ZipFile, name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=(2024, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_STORED
    start = zf.fp.tell() + 30 + len(name.encode())
    pad = (-(start + 4)) % 64
    info.extra = b"FB" + pad.to_bytes(2, "little") + b"Z" * pad  # what torch's writer pads with
    return info


def write_random_pth(path: Path, params_json: Path = FULL_SIZE, seed: int = 0) -> Path:
    import argparse as _argparse

    spec = json.loads(params_json.read_text())
    storage_cls, rebuild = _fake_torch()
    alias_of = {b: a for a, b in spec["aliases"]}
    refs: dict[str, _Ref] = {}
    sd = collections.OrderedDict()
    entries = spec["state_dict"]
    for k, e in enumerate(entries):
        shape = tuple(e["shape"])
        if e["key"] in alias_of:
            continue
        refs[e["key"]] = _Ref(str(k), int(np.prod(shape, dtype=np.int64)))
    for e in entries:
        ref = refs[alias_of.get(e["key"], e["key"])]
        sd[e["key"]] = _Tensor(ref, tuple(e["shape"]), rebuild)
    obj = {"model": sd, "args": _argparse.Namespace(model=spec["constructor_string"]), "epoch": 0}

    class _Pickler(pickle.Pickler):
        def persistent_id(self, o):
            if isinstance(o, _Ref):
                return ("storage", storage_cls, o.key, "cpu", o.numel)
            return None

    import io

    buf = io.BytesIO()
    _Pickler(buf, protocol=2).dump(obj)
    rng = np.random.default_rng(seed)
    tmp = path.with_suffix(".partial")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("archive/data.pkl", buf.getvalue())
        zf.writestr("archive/byteorder", "little")
        for ref in refs.values():
            with zf.open(_aligned_member(zf, f"archive/data/{ref.key}"), "w") as f:
                for s in range(0, ref.numel, 1 << 22):
                    f.write((0.02 * rng.standard_normal(min(1 << 22, ref.numel - s), np.float32)).tobytes())
        zf.writestr("archive/version", "3\n")
    tmp.rename(path)
    return path


_CHILD = r"""
import json, resource, sys, time
import numpy as np, jax, flax  # the baseline every run pays
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
from monst3r_jax.io.checkpoint import load_model
t = time.perf_counter()
model, params = load_model(sys.argv[1])
wall = time.perf_counter() - t
nbytes = sum(int(np.asarray(x).nbytes) for x in jax.tree.leaves(params))
rss_now = int(open('/proc/self/statm').read().split()[1]) * 4096 / 2**20
out = {"peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "baseline_mb": base,
       "rss_after_mb": rss_now, "params_mb": nbytes / 2**20, "wall_s": wall}
if len(sys.argv) > 2:
    from monst3r_jax.inference import pairwise_inference
    h, w = (int(v) for v in sys.argv[2].split("x"))
    imgs = np.random.default_rng(0).uniform(-1, 1, (2, h, w, 3)).astype(np.float32)
    t = time.perf_counter()
    res = pairwise_inference(model, params, imgs, np.array([[0, 1], [1, 0]]), batch_size=2, progress=False)
    out.update(pair_s=time.perf_counter() - t, pair_finite=bool(np.isfinite(res["pts1"]).all()),
               peak_pair_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
print(json.dumps(out))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pth", type=Path, default=Path(tempfile.gettempdir()) / "monst3r_full_random.pth")
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--pair", default=None, help="HxW: also run one symmetrized pair after the load (288x512)")
    args = ap.parse_args(argv)
    if not args.pth.exists():
        print(f"writing {args.pth} ...", flush=True)
        write_random_pth(args.pth)
    print(f"checkpoint {args.pth} ({args.pth.stat().st_size / 2**30:.2f} GiB); load average "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    pair = f" | peak with one {args.pair} pair (MiB) | pair wall (s) |" if args.pair else " |"
    print("| run | peak RSS at load (MiB) | interpreter baseline (MiB) | RSS after load (MiB) | params (MiB) | wall (s)"
          + pair)
    print("|---|---|---|---|---|---|" + ("---|---|" if args.pair else ""))
    for r in range(args.runs):
        # run outside the checkout so that PYTHONPATH (default: this checkout) picks the tree measured
        env = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH") or str(HERE.parent)}
        argv = [sys.executable, "-c", _CHILD, str(args.pth.absolute())] + ([args.pair] if args.pair else [])
        out = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
        if out.returncode:
            print(out.stderr[-3000:])
            return 1
        m = json.loads(out.stdout.strip().splitlines()[-1])
        tail = f" {m['peak_pair_mb']:.0f} | {m['pair_s']:.1f} |" if args.pair else ""
        print(f"| {r} | {m['peak_mb']:.0f} | {m['baseline_mb']:.0f} | {m['rss_after_mb']:.0f} | "
              f"{m['params_mb']:.0f} | {m['wall_s']:.1f} |{tail}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
