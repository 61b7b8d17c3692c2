"""Layering (STYLE.md, issue 8 item 9): a lower package never imports an upper one.

openpi_bridge (pi0.5 as openpi computes it) < psr_jax (the paper) < psr_train / psr_eval (programs).
Every import in every module counts, including lazy ones inside functions and `importlib.import_module`
calls with a literal name.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# package folder -> top-level import names it must never import
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "openpi_bridge": ("psr_jax", "psr_train", "psr_eval"),
    "psr_jax": ("psr_train", "psr_eval"),
}


def imported_modules(source: str) -> list[tuple[int, str]]:
    """(line, module name) of every import statement and literal `import_module(...)` in `source`."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                found.append((node.lineno, node.args[0].value))
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_lower_layer_imports_no_upper_layer(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no modules under {ROOT / package}"
    offenders = [
        f"{f.relative_to(ROOT)}:{line} imports {name}"
        for f in files
        for line, name in imported_modules(f.read_text())
        if name.split(".")[0] in FORBIDDEN[package]
    ]
    assert not offenders, "\n".join(offenders)


def test_scanner_sees_lazy_and_dynamic_imports():
    src = "def f():\n    from psr_jax.x import y\n    import importlib\n    importlib.import_module('psr_eval.cli')\n"
    assert [n for _, n in imported_modules(src)] == ["psr_jax.x", "importlib", "psr_eval.cli"]
