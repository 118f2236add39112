#!/usr/bin/env python3
"""Stored executables (`monst3r_jax.aot`) vs ``jax.export`` + JAX's persistent cache vs the persistent cache alone.

Each run is one fresh ``monst3r-jax align --pairs P --output D`` process (the bench scene's saved pairs, as in
``benchmarks/align_e2e.py``) under ``/usr/bin/time -v``, with the programs that ``tuned_jit(..., persist=True)``
marks (the LM step and objective, the self-mask PairViewer and votes, the MST kernels, the output decode)
handled one of three ways:

* ``store``: the package as it is: the compiled executable is stored and loaded without tracing or lowering.
* ``export``: ``jax.export`` of the jitted function, serialised beside the cache; a new process deserialises
  it and compiles ``jax.jit(exported.call)`` with the same compiler options, which JAX's persistent cache
  then loads (no tracing of the Python function, but a lowering of the exported module, its cache key and
  the cache read). Needs ``flatbuffers``.
* ``jit``: neither: JAX's persistent cache alone (trace + lower + cache read in every process).

``warm``: one process fills each mode's cache, then the timed processes; ``cold``: an empty cache per process.
The modes alternate within each round (order reversed every other round), so a drift of the machine's speed
hits all of them alike. Printed per run: wall, CPU time (user + system: less sensitive than the wall to other
jobs on the cores) and peak RSS of the process, the time JAX reports in its
compile pipeline (``jax.monitoring`` durations: tracing, lowering, cache reads, backend compile) and a digest
of the written poses and depths (the same digest = the same results).

Usage: python benchmarks/aot.py [--scene room_orbit] [--modes store,export,jit] [--rounds 3] [--cache warm|cold]
       [--frames N] [--work DIR] [--reuse]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from align_e2e import export, time_v  # noqa: E402

# run inside each measured process: installs the mode, collects JAX's compile-pipeline durations, runs the CLI
_CHILD = r"""
import json, sys, time
import jax.monitoring as mon
DUR = {}
def listen(event, duration, **kw):
    DUR[event] = DUR.get(event, 0.0) + duration
mon.register_event_duration_secs_listener(listen)
mode = sys.argv[1]
from monst3r_jax import aot
if mode == "jit":
    aot.PersistentFunction._find = lambda self, args, kwargs: None
elif mode == "export":
    import jax

    def load_or_compile(self, arguments, statics, tree, avals, fingerprint):
        path = self._path(statics, tree, avals, fingerprint)
        if path is None:
            return None
        path = path.with_suffix(".jexport")
        if path.exists():
            exp = jax.export.deserialize(bytearray(path.read_bytes()))
        else:
            exp = jax.export.export(self._make_jit())(**arguments)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(exp.serialize())
        dynamic = {k: v for k, v in arguments.items() if k not in self._static}
        return jax.jit(exp.call, compiler_options=self._options()).lower(**dynamic).compile()

    aot.PersistentFunction._load_or_compile = load_or_compile
from monst3r_jax.cli import main
t0 = time.perf_counter()
rc = main(sys.argv[2:])
keep = ("trace", "lower", "compil", "cache", "backend")
jax_s = sum(v for k, v in DUR.items() if any(w in k for w in keep) and "saved" not in k)
print("AOTBENCH " + json.dumps({"rc": rc, "cli_s": time.perf_counter() - t0, "jax_pipeline_s": jax_s,
                                "events": {k: round(v, 3) for k, v in DUR.items()}}))
"""


def digest(out: pathlib.Path) -> str:
    import numpy as np

    from monst3r_jax.outputs import read_output_folder

    rec = read_output_folder(out)
    h = hashlib.sha256()
    for a in (rec.c2w, rec.intrinsics, rec.depths, rec.dynamic_masks):
        h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
    return h.hexdigest()[:12]


def run(mode: str, pairs: pathlib.Path, out: pathlib.Path, cache: pathlib.Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, MONST3R_JAX_CACHE=str(cache))
    cmd = ["/usr/bin/time", "-v", sys.executable, "-c", _CHILD, mode, "align", "--pairs", str(pairs),
           "--output", str(out)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=pathlib.Path(__file__).resolve().parents[1])
    if r.returncode != 0:
        raise RuntimeError(f"{mode}: align failed ({r.returncode}):\n{r.stderr[-3000:]}")
    child = json.loads(r.stdout.split("AOTBENCH ", 1)[1].splitlines()[0])
    return dict(mode=mode, **time_v(r.stderr), cli_s=child["cli_s"],
                jax_pipeline_s=child["jax_pipeline_s"],
                digest=digest(out), load=os.getloadavg()[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="room_orbit")
    ap.add_argument("--modes", default="store,export,jit")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cache", default="warm", choices=("warm", "cold"))
    ap.add_argument("--frames", type=int, default=None, help="first N frames only (export_pairs.py --frames)")
    ap.add_argument("--work", default="/tmp/monst3r_aot_bench")
    ap.add_argument("--reuse", action="store_true", help="warm: keep caches filled by an earlier run (no fill runs)")
    args = ap.parse_args()
    work = pathlib.Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    pairs = export(args.scene, work, args.frames)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    caches = {m: work / f"cache_{m}" for m in modes}
    if args.cache == "warm":
        for m in (m for m in modes if not (args.reuse and caches[m].exists())):
            shutil.rmtree(caches[m], ignore_errors=True)
            print(f"fill {m}: {json.dumps(run(m, pairs, work / f'out_{m}', caches[m]))}", flush=True)
    rows = []
    for k in range(args.rounds):
        for m in (modes if k % 2 == 0 else modes[::-1]):
            if args.cache == "cold":
                shutil.rmtree(caches[m], ignore_errors=True)
            row = run(m, pairs, work / f"out_{m}", caches[m])
            rows.append(row)
            print(f"round {k}: {json.dumps(row)}", flush=True)
    print(f"\n{args.scene}, cache {args.cache}, {args.rounds} rounds (min / median; load average at each run "
          f"{min(r['load'] for r in rows):.1f}-{max(r['load'] for r in rows):.1f})\n")
    print("| mode | wall s | CPU s (user + system) | JAX compile pipeline s | peak RSS MB | results digest |")
    print("|---|---|---|---|---|---|")
    for m in modes:
        rs = [r for r in rows if r["mode"] == m]

        def stat(key, rs=rs):
            v = [r[key] for r in rs]
            return f"{min(v):.2f} / {statistics.median(v):.2f}"

        print(f"| {m} | {stat('wall_s')} | {stat('cpu_s')} | {stat('jax_pipeline_s')} | {stat('peak_rss_mb')} | "
              f"{', '.join(sorted({r['digest'] for r in rs}))} |")


if __name__ == "__main__":
    main()
