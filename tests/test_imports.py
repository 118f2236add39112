"""The package's imports point one way: no cycle among its modules, and late (function-level) imports only in
commands/ or where listed below with their reason. A static walk of the sources (ast), nothing is imported."""

from __future__ import annotations

import ast
import pathlib

PKG = pathlib.Path(__file__).resolve().parents[1] / "monst3r_jax"

# Allowed cycles, each as the sorted modules of one strongly connected component.
ALLOWED_CYCLES: set[tuple[str, ...]] = set()  # none: every layer imports one way

# Late imports outside commands/: (importing module, imported module) -> the reason, one line each.
LATE_ALLOWED = {
    # align: the mask programs, the flow backend and the clean-up load only when the configuration asks for them
    ("monst3r_jax.align.stages", "monst3r_jax.align.masks"): "the self-mask programs load only when masks are made",
    ("monst3r_jax.align.stages", "monst3r_jax.align.large_movers"): "the large-mover programs load only with masks",
    ("monst3r_jax.align.stages", "monst3r_jax.cleanup"): "the clean-up loads only with clean_depth",
    ("monst3r_jax.align.stages", "monst3r_jax.flow"): "cv2 (DIS flow) loads only when flows must be computed",
    ("monst3r_jax.align.stages", "monst3r_jax.geometry.motion"): "the motion masks load only when masks are made",
    ("monst3r_jax.align.masks", "monst3r_jax.geometry.motion"): "the mask programs load only when masks are made",
    ("monst3r_jax.align.masks", "monst3r_jax.geometry.pair_viewer"): "the PairViewer loads only for self masks",
    # the CLI: `--help` and argument errors answer without importing JAX
    ("monst3r_jax.cli", "monst3r_jax.jit"): "JAX loads only once a command runs",
    ("monst3r_jax.cli", "monst3r_jax.utils"): "process set-up only once a command runs",
    ("monst3r_jax.cli", "monst3r_jax"): "the version string, read when the parser is built",
    ("monst3r_jax.outputs", "monst3r_jax"): "the version string, read when the run record is written",
    ("monst3r_jax.report", "monst3r_jax.eval.pose"): "scipy loads only when a ground truth is drawn",
    # flow and SAM2 backends: the Flax model of the configured backend loads only when it is built
    ("monst3r_jax.flow.choice", "monst3r_jax.flow"): "the flow checkpoint loads only when a learned flow is built",
    ("monst3r_jax.flow.choice", "monst3r_jax.flow.raft_backend"): "the RAFT backend loads only when it is built",
    ("monst3r_jax.flow.flow_load", "monst3r_jax.atomic"): "only the weight conversion writes files",
    ("monst3r_jax.flow.flow_load", "monst3r_jax.io.hf"): "the Hub client loads only for repo ids",
    ("monst3r_jax.flow.flow_params", "monst3r_jax.flow.raft_v1"): "the RAFT model loads only for its config",
    ("monst3r_jax.flow.flow_params", "monst3r_jax.flow.sea_raft"): "the SEA-RAFT model loads only for its config",
    ("monst3r_jax.sam2.load", "monst3r_jax.sam2.keys_video"): "the video-model keys load only with the weights",
    ("monst3r_jax.sam2.load", "monst3r_jax.sam2.model"): "flax loads only when the model is built",
    ("monst3r_jax.sam2.refiner", "monst3r_jax.sam2"): "the refiner's entry point loads on the first call",
    ("monst3r_jax.sam2.refiner", "monst3r_jax.sam2.load"): "the weights load only in from_weights",
    ("monst3r_jax.train.trainer", "monst3r_jax.atomic"): "only the metrics rewrite after a resume writes files",
    # the runner above the pipeline loads the stages a benchmark needs (pose-only runs skip the alignment)
    ("monst3r_jax.eval.runner", "monst3r_jax.align.api"): "the alignment loads only for runs that align",
    ("monst3r_jax.eval.runner", "monst3r_jax.align.config"): "the alignment loads only for runs that align",
    ("monst3r_jax.eval.runner", "monst3r_jax.align.pairs_io"): "the alignment loads only for runs that align",
    ("monst3r_jax.eval.runner", "monst3r_jax.eval.pose"): "scipy loads only for pose metrics",
    ("monst3r_jax.eval.runner", "monst3r_jax.images"): "PIL loads only for runs that read frames",
    ("monst3r_jax.eval.runner", "monst3r_jax.outputs"): "the writer loads only for runs that write folders",
    ("monst3r_jax.eval.runner", "monst3r_jax.utils"): "only the timed runs measure the peak memory",
    # checkpoints: flax and the converter load only for the format that needs them
    ("monst3r_jax.io.checkpoint", "monst3r_jax.io.convert"): "the torch converter loads only for .pth files",
    ("monst3r_jax.io.checkpoint", "monst3r_jax.model.croco"): "flax loads only when a model is built",
    # the writer: the GLB scene and the HTML report are written only when asked for
    ("monst3r_jax.outputs", "monst3r_jax.colormaps"): "matplotlib-free colormaps load only for the GLB",
    ("monst3r_jax.outputs", "monst3r_jax.glb"): "the GLB writer loads only when a scene is written",
    ("monst3r_jax.outputs", "monst3r_jax.report"): "the report loads only when a report is written",
    # the pipeline loads each stage when it runs it (a pairs-only run never loads the alignment)
    ("monst3r_jax.pipeline", "monst3r_jax.align.api"): "the alignment loads only when it runs",
    ("monst3r_jax.pipeline", "monst3r_jax.align.mst"): "the MST init loads only when it runs",
    ("monst3r_jax.pipeline", "monst3r_jax.align.pairs_io"): "the pairs file loads only when saved",
    ("monst3r_jax.pipeline", "monst3r_jax.geometry.focal"): "the two-frame path only",
    ("monst3r_jax.pipeline", "monst3r_jax.geometry.pair_viewer"): "the two-frame path only",
    ("monst3r_jax.pipeline", "monst3r_jax.geometry.pnp"): "the two-frame path only",
    ("monst3r_jax.pipeline", "monst3r_jax.inference"): "flax loads only when the network runs",
    # training: the data sources and the model load for the configuration that names them
    ("monst3r_jax.train.step", "monst3r_jax.train.losses"): "the test criterion loads only for validation",
    ("monst3r_jax.train.trainer", "monst3r_jax.data.mixtures"): "dataset mixtures load only when configured",
    ("monst3r_jax.train.trainer", "monst3r_jax.data.readers"): "dataset readers load only when configured",
    ("monst3r_jax.train.trainer", "monst3r_jax.data.synthetic"): "synthetic scenes load only when configured",
    ("monst3r_jax.train.trainer", "monst3r_jax.io.checkpoint"): "weights load only with cfg.init",
    ("monst3r_jax.train.trainer", "monst3r_jax.model.croco"): "flax loads only when the model is built",
    ("monst3r_jax.train.trainer", "monst3r_jax.train.optim"): "only the learning-rate readout needs it",
}


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _resolve(importer: str, node) -> list[str]:
    """The package modules an import statement names (a ``from X import y`` of a submodule y names X.y)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            pkg = importer if MODULES[importer].name == "__init__.py" else importer.rsplit(".", 1)[0]
            for _ in range(node.level - 1):
                pkg = pkg.rsplit(".", 1)[0]
            base = f"{pkg}.{base}" if base else pkg
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
    out = []
    for n in names:
        while n and n not in MODULES:  # `import monst3r_jax.a.b` of a module; `from m import attr` -> m
            n = n.rpartition(".")[0]
        if n.startswith("monst3r_jax") and n != importer:
            out.append(n)
    return out


def _type_checking_only(node, parents) -> bool:
    return any(isinstance(p, ast.If) and "TYPE_CHECKING" in ast.unparse(p.test) for p in parents)


def _imports() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(module-level edges, function-level edges): importer -> imported package modules."""
    top: dict[str, set[str]] = {m: set() for m in MODULES}
    late: dict[str, set[str]] = {m: set() for m in MODULES}

    def walk(module, node, parents, in_function):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)) and not _type_checking_only(child, parents):
                (late if in_function else top)[module].update(_resolve(module, child))
            nested = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            walk(module, child, parents + [child], nested)

    for module, path in MODULES.items():
        walk(module, ast.parse(path.read_text(), str(path)), [], False)
    return top, late


def _cycles(edges: dict[str, set[str]]) -> set[tuple[str, ...]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), set()

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.add(tuple(sorted(comp)))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_walk_sees_the_package():
    top, late = _imports()
    assert len(MODULES) > 50
    assert "monst3r_jax.aot" in top["monst3r_jax.jit"]  # a module-level import
    assert "monst3r_jax.geometry.pnp_refine" in top["monst3r_jax.geometry.pnp"]


def test_no_import_cycle_among_modules():
    """Module-level and function-level imports together: a late import that closes a cycle still makes two
    layers depend on each other."""
    top, late = _imports()
    both = {m: top[m] | late[m] for m in MODULES}
    assert _cycles(top) <= ALLOWED_CYCLES, _cycles(top) - ALLOWED_CYCLES
    assert _cycles(both) <= ALLOWED_CYCLES, _cycles(both) - ALLOWED_CYCLES


def test_late_imports_only_in_commands_or_listed():
    _, late = _imports()
    found = {(m, n) for m, ns in late.items() for n in ns if not m.startswith("monst3r_jax.commands.")}
    assert found <= set(LATE_ALLOWED), sorted(found - set(LATE_ALLOWED))
    assert set(LATE_ALLOWED) <= found, sorted(set(LATE_ALLOWED) - found)  # a gone import is unlisted too
