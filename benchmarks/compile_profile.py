#!/usr/bin/env python3
"""Per-program XLA compile cost of one fresh ``monst3r-jax align`` process (empty compilation cache by default).

Runs the CLI in a child process whose XLA backend compile (``jax._src.compiler.backend_compile_and_load``,
what JAX calls when no cache entry is found) is timed per program: wall seconds and process CPU seconds
(user + system of the whole process during the compile; other threads are idle while the dispatching thread
compiles, apart from work dispatched before it; on a loaded machine both inflate, so compare runs taken side by
side), the program's StableHLO size (lines), the resident set before the compile and the growth of the process's
peak RSS during it (the compile's memory above the process's earlier peak). Also printed: the process's wall
time and peak RSS (``/usr/bin/time -v``) and the load average.

Usage: python benchmarks/compile_profile.py [--scene room_orbit] [--solver lm] [--cache cold|warm] [--top 25]
       [--frames N] [--work DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from align_e2e import export, time_v  # noqa: E402

_CHILD = r"""
import json, resource, sys, time
from jax._src import compiler
ROWS = []
_orig = compiler.backend_compile_and_load

def timed(backend, module, *args, **kwargs):
    name = str(module.operation.attributes["sym_name"]).strip('"')
    lines = str(module).count("\n")
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with open("/proc/self/statm") as f:
        cur = int(f.read().split()[1]) * resource.getpagesize() / 2**20
    t0, c0 = time.perf_counter(), time.process_time()
    out = _orig(backend, module, *args, **kwargs)
    ROWS.append(dict(name=name, wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0, hlo_lines=lines,
                     rss_before_mb=cur, peak_before_mb=rss0 / 1024,
                     peak_growth_mb=(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024))
    return out

compiler.backend_compile_and_load = timed
from monst3r_jax.cli import main
rc = main(sys.argv[1:])
print("COMPILEPROFILE " + json.dumps(ROWS))
"""


def profile(pairs: pathlib.Path, out: pathlib.Path, solver: str, cache: pathlib.Path, root: pathlib.Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, MONST3R_JAX_CACHE=str(cache))
    cmd = ["/usr/bin/time", "-v", sys.executable, "-c", _CHILD, "align", "--pairs", str(pairs), "--output", str(out),
           "--solver", solver]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=root)
    if r.returncode != 0:
        raise RuntimeError(f"align failed ({r.returncode}):\n{r.stderr[-3000:]}")
    rows = json.loads(r.stdout.split("COMPILEPROFILE ", 1)[1].splitlines()[0])
    return dict(**time_v(r.stderr), load=os.getloadavg(), programs=rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="room_orbit")
    ap.add_argument("--solver", default="lm", choices=("lm", "adam"))
    ap.add_argument("--cache", default="cold", choices=("cold", "warm"))
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--work", default="/tmp/monst3r_compile_profile")
    ap.add_argument("--root", default=str(pathlib.Path(__file__).resolve().parents[1]),
                    help="checkout whose monst3r_jax is profiled (default: this one)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    work = pathlib.Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    pairs = export(args.scene, work, args.frames)
    cache, out = work / "xla_cache", work / "out"
    shutil.rmtree(cache, ignore_errors=True)
    if args.cache == "warm":
        profile(pairs, out, args.solver, cache, pathlib.Path(args.root))
    res = profile(pairs, out, args.solver, cache, pathlib.Path(args.root))
    progs = sorted(res["programs"], key=lambda r: -r["cpu_s"])
    print(f"{args.scene} {args.solver} cache {args.cache}: wall {res['wall_s']:.1f} s, CPU {res['cpu_s']:.1f} s, "
          f"peak RSS {res['peak_rss_mb']:.0f} MB, load {' '.join(f'{x:.2f}' for x in res['load'])}; "
          f"{len(progs)} compiles, {sum(r['cpu_s'] for r in progs):.1f} CPU s, {sum(r['wall_s'] for r in progs):.1f} s")
    print("| program | compile CPU s | wall s | HLO lines | RSS before MB | peak before MB | peak growth MB |\n"
          "|---|---|---|---|---|---|---|")
    for r in progs[:args.top]:
        print(f"| {r['name']} | {r['cpu_s']:.2f} | {r['wall_s']:.2f} | {r['hlo_lines']} | {r['rss_before_mb']:.0f} | "
              f"{r['peak_before_mb']:.0f} | {r['peak_growth_mb']:.0f} |")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
