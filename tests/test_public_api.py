"""The public API resolves, and the README's commands are what .ci/run executes."""

import pathlib
import subprocess

import monst3r_jax

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_every_export_resolves():
    for name in monst3r_jax.__all__:
        obj = getattr(monst3r_jax, name)
        assert getattr(obj, "__name__", name) == name or callable(obj)


def test_readme_has_two_setup_commands_and_ci_runs_the_test_one():
    readme = (REPO / "README.md").read_text()
    for marker in ("demo-command", "test-command"):
        assert readme.count(f"<!-- {marker} -->") == 1 and readme.count(f"<!-- /{marker} -->") == 1
    ci = (REPO / ".ci" / "run").read_text()
    assert "test-command" in ci and "README.md" in ci
    out = subprocess.run(["awk", "/<!-- test-command -->/{f=1;next} /<!-- \\/test-command -->/{f=0} f",
                          str(REPO / "README.md")], capture_output=True, text=True, check=True).stdout
    lines = [ln for ln in out.splitlines() if ln.strip() and not ln.startswith("```")]
    assert len(lines) == 1 and "pytest" in lines[0] and 'pip install -e ".[dev]"' in lines[0]


def test_cli_lists_commands():
    from monst3r_jax.cli import build_parser

    help_text = build_parser().format_help()
    for cmd in ("reconstruct", "align", "demo", "convert", "eval", "view"):
        assert cmd in help_text


def test_align_surface_is_lazy():
    """``from monst3r_jax.align import AlignConfig`` loads neither JAX nor a solver (fresh interpreter), and
    every name the package exports resolves."""
    code = ("import sys; from monst3r_jax.align import AlignConfig; AlignConfig(niter=3); "
            "bad = [m for m in ('jax', 'monst3r_jax.align.lm', 'monst3r_jax.align.adam', 'monst3r_jax.align.api') "
            "if m in sys.modules]; print(bad); assert not bad, bad")
    subprocess.run([__import__("sys").executable, "-c", code], cwd=REPO, check=True, capture_output=True)
    import monst3r_jax.align as align

    for name in align.__all__:
        assert getattr(align, name) is not None
    assert {"global_align", "AlignResult", "LMConfig", "LMSolver", "AdamSolver"} <= set(align.__all__)
    assert {"AlignResult", "LMConfig"} <= set(monst3r_jax.__all__)
