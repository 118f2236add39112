"""Package layout: size limits in align/, align imports neither outputs nor eval (import cycles: test_imports.py).

The import graph is read statically (ast): every ``import`` / ``from ... import`` of a ``monst3r_jax`` module,
at any depth of the file (late imports count too), resolved to the module it names (a package's
``__init__`` for ``from pkg import name`` when ``pkg.name`` is no module).
"""

from __future__ import annotations

import ast
import pathlib

PKG = pathlib.Path(__file__).resolve().parents[1] / "monst3r_jax"
MAX_LINES = 400
MAX_FUNCTION_LINES = 80


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = p.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _imports(name: str, path: pathlib.Path, mods: dict) -> set[str]:
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name in mods}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if not base.startswith("monst3r_jax"):
                continue
            for a in node.names:
                sub = f"{base}.{a.name}"
                found.add(sub if sub in mods else base)
    found.discard(name)
    return {m for m in found if m in mods}


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: _imports(m, p, mods) for m, p in mods.items()}


def test_align_imports_neither_outputs_nor_eval():
    graph = _graph()
    for m, ts in graph.items():
        if m.startswith("monst3r_jax.align"):
            bad = {t for t in ts if t == "monst3r_jax.outputs" or t.startswith("monst3r_jax.eval")
                   or t.startswith("monst3r_jax.commands") or t == "monst3r_jax.pipeline"}
            assert not bad, (m, bad)


def test_align_module_and_function_sizes():
    for p in sorted((PKG / "align").glob("*.py")):
        text = p.read_text()
        assert text.count("\n") <= MAX_LINES, f"{p.name}: {text.count(chr(10))} lines (limit {MAX_LINES})"
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                assert n <= MAX_FUNCTION_LINES, f"{p.name}:{node.lineno} {node.name}: {n} lines"


def test_tests_have_one_conftest():
    """Tests import shared_path from ``conftest``; a second conftest.py below tests/ shadows that module name
    for every test module collected after it (the whole suite then fails to collect)."""
    tests = pathlib.Path(__file__).resolve().parent
    assert sorted(p.relative_to(tests).as_posix() for p in tests.rglob("conftest.py")) == ["conftest.py"]
