"""monst3r_jax.geometry stays readable: modules of at most ~400 lines, functions of at most ~80 (a static walk)."""

from __future__ import annotations

import ast
import pathlib

GEOMETRY = pathlib.Path(__file__).resolve().parents[1] / "monst3r_jax" / "geometry"
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 80


def _functions(tree):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


def test_geometry_modules_and_functions_are_small():
    long_modules, long_functions = [], []
    for path in sorted(GEOMETRY.glob("*.py")):
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long_modules.append(f"{path.name}: {len(text.splitlines())} lines")
        for fn in _functions(ast.parse(text, str(path))):
            start = min([fn.lineno] + [d.lineno for d in fn.decorator_list])
            n = fn.end_lineno - start + 1
            if n > MAX_FUNCTION_LINES:
                long_functions.append(f"{path.name}:{fn.lineno} {fn.name}: {n} lines")
    assert not long_modules, long_modules
    assert not long_functions, long_functions
