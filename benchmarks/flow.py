"""Learned optical flow benchmark: real-size SEA-RAFT (spring-M) and RAFT v1, random weights, any device.

    python benchmarks/flow.py                                   # both nets, 288x512, 20 iters, batch 1
    python benchmarks/flow.py --models sea_raft_m --batch 1,4   # several batch sizes
    python benchmarks/flow.py --demo-graph 65 --demo-flows 24   # the 65-frame demo graph's flow stage, reduced
    python benchmarks/flow.py --dtype bfloat16                  # the bfloat16 compute option

Each configuration runs in a fresh subprocess (so the peak RSS is its own): the model is loaded with
``load_flow_model`` from a checkpoint written once under ``--cache`` (default
``$XDG_CACHE_HOME/monst3r_jax/bench_flow``; random init via ``init_flow_model``, the values do not change the
cost): ``--layout hf`` (default) a Hugging Face folder (``model.safetensors``, the layout SEA-RAFT's weights are
published in), ``--layout orbax`` an orbax folder of ``save_flow_model``. Then jitted and compiled ahead
(``lower().compile()``, then ``utils.release_memory()``, as ``RAFTFlow`` does), called once (the first call:
trace + compile + run), then ``--runs`` timed calls. Reported: first call, the timed calls, median seconds per
call and per flow (call / batch), peak RSS (``ru_maxrss``, the whole process), next to the official PyTorch
figures of ``../shared/fixtures/flow/README.md`` §5 (CPU, 2 threads, taken at load 7-9 on the shared 2-core
machine: compare runs made under similar load, or say which is quieter). JAX picks the device (CPU, or a GPU
when one is visible); the device is printed.

The RSS after the imports, the load and the compile and XLA's own count of the program's temporaries
(``memory_analysis()``) are printed too, to show where the memory goes.

``--demo-graph N``: the flow stage of ``reconstruct`` on N frames (swinstride-5, symmetrised: 65 frames ->
~600 edges, both directions), through ``make_flow_backend`` as the pipeline builds it (``RAFTFlow``, each
distinct directed pair once, batches of ``--batch``, default the pipeline's 12; float16 flows).
On a GPU the whole graph: ``python benchmarks/flow.py --demo-graph 65 --demo-flows 0 --models sea_raft_m``.
``--demo-flows K`` runs only the first K distinct directed flows (a whole run takes hours on 2 CPU cores) and
extrapolates: total = first batch (with its compile) + per-flow time of the later batches x the remaining flows;
the printout says which numbers are measured and which are extrapolated.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(HERE.parent))  # this checkout's monst3r_jax, as the children get it
OFFICIAL = {  # fixture README §5: torch 2.13 CPU, 2 threads, 288x512, 20 iters, one forward per call, load 7-9
    ("sea_raft_m", 1): dict(first_s=11.7, per_flow_s=12.90, peak_mib=647),
    ("sea_raft_m", 12): dict(first_s=230.5, per_flow_s=13.37, peak_mib=2589),
    ("raft_v1", 1): dict(first_s=10.3, per_flow_s=11.75, peak_mib=562),
    ("raft_v1", 12): dict(first_s=140.9, per_flow_s=12.19, peak_mib=2118),
}
TARGET = "per flow <= 0.7x official, first call < 60 s, peak RSS <= official"


_CHILD_ENV = dict(os.environ)  # the children see the device as the caller did (the parent runs on the CPU)


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _device_peak_mib() -> float | None:
    """Peak bytes in use on the device (GPU/TPU; None on the CPU, where the RSS is the number)."""
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats["peak_bytes_in_use"] / 2**20 if "peak_bytes_in_use" in stats else None


def checkpoint(variant: str, cache: Path, layout: str = "hf") -> Path:
    """A random-init real-size network (written once): an HF folder (``model.safetensors``, torch names, the
    shortcut-norm aliases dropped as ``save_pretrained`` does) or an orbax folder."""
    from monst3r_jax.flow import flow_variant, init_flow_model, save_flow_model

    if layout == "orbax":
        folder = cache / variant
        if not (folder / "flow_config.json").is_file():
            save_flow_model(folder, *init_flow_model(flow_variant(variant), seed=0), overwrite=True)
        return folder
    from safetensors.numpy import save_file

    from monst3r_jax.flow.flow_load import torch_state_dict

    folder = cache / f"{variant}-hf"
    if not (folder / "model.safetensors").is_file():
        sd = torch_state_dict(*init_flow_model(flow_variant(variant), seed=0), aliases=False)
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / "model.safetensors.tmp"
        save_file(sd, str(tmp))
        tmp.replace(folder / "model.safetensors")
    return folder


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024


def _frames(n: int, h: int, w: int, seed: int = 0):
    """(n, h, w, 3) uint8 smooth random frames, each a shifted crop of one canvas (a structured correlation)."""
    import numpy as np
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    canvas = gaussian_filter(rng.standard_normal((h + 4 * n, w + 4 * n, 3)), (4, 4, 0))
    canvas = (255 * (canvas - canvas.min()) / (np.ptp(canvas) + 1e-9)).astype(np.uint8)
    return np.stack([canvas[2 * k:2 * k + h, 3 * k:3 * k + w] for k in range(n)])


def child_single(a) -> dict:
    import jax
    import numpy as np

    from monst3r_jax.flow import load_flow_model
    from monst3r_jax.utils import release_memory

    imgs = _frames(2, a.height, a.width).astype(np.float32)
    rss = {"imports": _rss_mib()}
    model, variables = load_flow_model(a.ckpt, dtype=a.dtype)
    rss["load"] = _rss_mib()
    x1 = jax.device_put(np.repeat(imgs[:1], a.batch, 0))
    x2 = jax.device_put(np.repeat(imgs[1:], a.batch, 0))
    t = time.perf_counter()
    fn = jax.jit(lambda v, p, q: model.apply(v, p, q, iters=a.iters)).lower(variables, x1, x2).compile()
    release_memory()
    rss["compile"] = _rss_mib()
    out = np.asarray(fn(variables, x1, x2))
    first = time.perf_counter() - t
    runs = []
    for _ in range(a.runs):
        t = time.perf_counter()
        np.asarray(fn(variables, x1, x2))
        runs.append(time.perf_counter() - t)
    temp = fn.memory_analysis().temp_size_in_bytes / 2**20 if fn.memory_analysis() is not None else float("nan")
    return dict(first_s=first, runs_s=runs, finite=bool(np.isfinite(out).all()), max_abs=float(np.abs(out).max()),
                peak_mib=_peak_mib(), device=str(jax.devices()[0]), rss=rss, temp_mib=temp,
                device_peak_mib=_device_peak_mib())


def child_demo(a) -> dict:
    import jax
    import numpy as np

    from monst3r_jax.align.graph import make_pairs
    from monst3r_jax.flow.choice import make_flow_backend

    images = _frames(a.demo_graph, a.height, a.width)
    edges = np.asarray(make_pairs(a.demo_graph, "swinstride-5-noncyclic", symmetrize=True))
    fwd = edges[edges[:, 0] < edges[:, 1]]  # the reverse of each is edge e + E/2: 2 distinct flows per row
    n = len(fwd) if a.demo_flows <= 0 else max(1, min(len(fwd), a.demo_flows // 2))
    sub = fwd[:n]
    name = "sea-raft" if a.model.startswith("sea_raft") else "raft"
    backend = make_flow_backend(name, a.ckpt, batch_size=a.batch, progress=False, dtype=a.dtype)
    backend.iters = a.iters
    t = time.perf_counter()
    backend(images, sub[: max(1, a.batch // 2)])  # one batch, its compile included
    first = time.perf_counter() - t
    t = time.perf_counter()
    fij, fji = backend(images, sub)
    wall = time.perf_counter() - t
    out_mib = (fij.nbytes + fji.nbytes) / 2**20
    return dict(edges=len(edges), distinct_flows=2 * len(fwd), flows_run=2 * n, first_s=first, wall_s=wall,
                per_flow_s=wall / (2 * n), out_mib_run=out_mib, out_mib_full=out_mib * len(fwd) / n,
                finite=bool(np.isfinite(fij).all() and np.isfinite(fji).all()),
                max_abs=float(max(np.abs(f[np.isfinite(f)]).max(initial=0) for f in (fij, fji))),
                nonfinite=int(sum((~np.isfinite(f)).sum() for f in (fij, fji))), peak_mib=_peak_mib(),
                device=str(jax.devices()[0]), device_peak_mib=_device_peak_mib())


def _run_child(args, extra: list[str]) -> dict:
    env = {**_CHILD_ENV, "PYTHONPATH": _CHILD_ENV.get("PYTHONPATH") or str(HERE.parent)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", *extra,
           "--height", str(args.height), "--width", str(args.width), "--iters", str(args.iters),
           "--runs", str(args.runs), "--dtype", args.dtype]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(HERE.parent))
    if r.returncode:
        raise SystemExit(f"child failed ({' '.join(extra)}):\n{r.stderr[-3000:]}")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    out["process_s"] = time.perf_counter() - t
    return out


def _load() -> str:
    return ", ".join(f"{x:.1f}" for x in os.getloadavg())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default="sea_raft_m,raft_v1")
    ap.add_argument("--batch", default=None,
                    help="comma-separated batch sizes (pairs per call); default 1, with --demo-graph the pipeline's 12")
    ap.add_argument("--layout", default="hf", choices=("hf", "orbax"), help="checkpoint the children load")
    ap.add_argument("--height", type=int, default=288)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "monst3r_jax" / "bench_flow"
    ap.add_argument("--cache", type=Path, default=cache)
    ap.add_argument("--demo-graph", type=int, default=0, help="frames of the demo graph (65); 0: off")
    ap.add_argument("--demo-flows", type=int, default=24, help="distinct directed flows actually run (0: all)")
    ap.add_argument("--child", nargs="*", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child is not None:
        kind, a.model, a.ckpt, a.batch = a.child[0], a.child[1], a.child[2], int(a.child[3])
        if kind == "demo":
            a.demo_graph, a.demo_flows = int(a.child[4]), int(a.child[5])
        print(json.dumps(child_demo(a) if kind == "demo" else child_single(a)))
        return 0
    os.environ["JAX_PLATFORMS"] = "cpu"  # writing the checkpoints must not claim the GPU the children measure on
    models = a.models.split(",")
    batches = [int(b) for b in (a.batch or ("12" if a.demo_graph else "1")).split(",")]
    ckpts = {m: checkpoint(m, a.cache, a.layout) for m in models}
    print(f"flow benchmark: {a.height}x{a.width}, {a.iters} iters, {a.dtype}, {a.layout} checkpoint; "
          f"load average {_load()}")
    if a.demo_graph:
        return _demo(a, models, batches, ckpts)
    print("| model | batch | device | first call (s) | timed calls (s) | median s/call | median s/flow | "
          "official s/flow | ratio | peak RSS (MiB) | official peak | load avg after |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for m in models:
        for b in batches:
            r = _run_child(a, ["single", m, str(ckpts[m]), str(b)])
            med = statistics.median(r["runs_s"]) if r["runs_s"] else r["first_s"]
            off = OFFICIAL.get((m, b), {})
            ratio = f"{med / b / off['per_flow_s']:.2f}x" if off else "-"
            print(f"| {m} | {b} | {r['device']} | {r['first_s']:.1f} | {', '.join(f'{x:.2f}' for x in r['runs_s'])} "
                  f"| {med:.2f} | {med / b:.2f} | {off.get('per_flow_s', '-')} | {ratio} | {r['peak_mib']:.0f} | "
                  f"{off.get('peak_mib', '-')} | {_load()} |" + ("" if r["finite"] else " NON-FINITE"), flush=True)
        dev = "" if r["device_peak_mib"] is None else f"; device peak {r['device_peak_mib']:.0f} MiB"
        print("  RSS (MiB) after " + ", ".join(f"{k} {v:.0f}" for k, v in r["rss"].items())
              + f"; XLA temporaries {r['temp_mib']:.0f} MiB{dev}", flush=True)
    print(f"official: fixture README §5 (first call {OFFICIAL[('sea_raft_m', 1)]['first_s']} / "
          f"{OFFICIAL[('raft_v1', 1)]['first_s']} s at batch 1). Targets: {TARGET}.")
    return 0


def _demo(a, models, batches, ckpts) -> int:
    print("| model | batch | device | edges | distinct flows | flows run | first batch (s) | wall of those (s) | "
          "s/flow | extrapolated total (s) | peak RSS (MiB) | peak less the flows (MiB) | extrapolated peak (MiB) "
          "| load avg after |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for m in models:
        for b in batches:
            r = _run_child(a, ["demo", m, str(ckpts[m]), str(b), str(a.demo_graph), str(a.demo_flows)])
            total = r["first_s"] + r["per_flow_s"] * r["distinct_flows"]
            peak = r["peak_mib"] + r["out_mib_full"] - r["out_mib_run"]
            print(f"| {m} | {b} | {r['device']} | {r['edges']} | {r['distinct_flows']} | {r['flows_run']} | "
                  f"{r['first_s']:.1f} | {r['wall_s']:.1f} | {r['per_flow_s']:.2f} | {total:.0f} | "
                  f"{r['peak_mib']:.0f} | {r['peak_mib'] - r['out_mib_run']:.0f} | {peak:.0f} | {_load()} |"
                  + ("" if r["finite"] else f" {r['nonfinite']} NON-FINITE values (max finite |flow| "
                     f"{r['max_abs']:.3g}; float16 holds up to 65504)")
                  + ("" if r["device_peak_mib"] is None else f" device peak {r['device_peak_mib']:.0f} MiB"),
                  flush=True)
    print("measured: first batch (compile + one batch), wall and s/flow of the reduced run (warm). Extrapolated: "
          "total = first batch + s/flow x every distinct directed flow (RAFTFlow computes each once; the official "
          "runs 2 x edges forwards, each flow twice); peak = measured peak + the output arrays of the flows "
          "not run (the batch part of the memory does not grow with the clip).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
