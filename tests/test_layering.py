"""Layering (STYLE.md; issue 8 item 9, issue 20 item 1): imports go one way, down.

    psr_eval.programs   the `psr` entry point and the programs that compose the others (demo, reproduce)
    psr_eval            simulation, offline and closed-loop evaluation, reports
    psr_train           training programs, the policy, serving
    psr_jax             the paper
    openpi_bridge       pi0.5 as openpi computes it

A module may import its own layer and the layers below it, never one above; `bench/` and `tests/` may import
anything. Every import in every module counts, lazy ones inside functions, relative ones and
`importlib.import_module` calls with a literal name included. The project's modules also import each other
without a circle (no module reaches itself through its imports, lazy ones included).
"""

from __future__ import annotations

import ast
import pathlib
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Bottom to top. A module belongs to the longest entry that is its name or a prefix of it (psr_eval.programs.cli:
# psr_eval.programs; psr_eval.sim.env: psr_eval).
LAYERS: tuple[str, ...] = ("openpi_bridge", "psr_jax", "psr_train", "psr_eval", "psr_eval.programs")


def package_dirs(root: pathlib.Path = ROOT) -> dict[str, pathlib.Path]:
    """Import name -> folder of every top-level package, as pyproject.toml installs them (psr_train = train/)."""
    tool = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    return {name: root / folder for name, folder in tool["package-dir"].items()}


def layer_of(module: str) -> int | None:
    """Index in LAYERS of the layer `module` belongs to; None outside the project (numpy, jax, ...)."""
    best = None
    for i, layer in enumerate(LAYERS):
        if (module == layer or module.startswith(layer + ".")) and (best is None or len(layer) > len(LAYERS[best])):
            best = i
    return best


def project_modules(root: pathlib.Path = ROOT) -> dict[str, pathlib.Path]:
    """Dotted module name -> file of every module of every installed package (packages as `pkg.__init__`)."""
    modules = {}
    for name, folder in package_dirs(root).items():
        for f in sorted(folder.rglob("*.py")):
            parts = f.relative_to(folder).with_suffix("").parts
            modules[".".join((name, *parts))] = f
    return modules


def imported_modules(source: str, module: str = "") -> list[tuple[int, str]]:
    """(line, module name) of every import statement and literal `import_module(...)` in `source`, the source of
    `module` (its dotted name; a package as `pkg.__init__`), which resolves relative imports. `from a import b`
    gives `a.b` (b may be a submodule: `from psr_eval import programs` is an import of psr_eval.programs)."""
    package = module.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            found += [(node.lineno, base if alias.name == "*" else f"{base}.{alias.name}") for alias in node.names]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                found.append((node.lineno, node.args[0].value))
    return found


def upward_imports(root: pathlib.Path = ROOT) -> list[str]:
    """'file:line (layer) imports name (layer)' for every import of a module from a layer above its own."""
    offenders = []
    for module, f in project_modules(root).items():
        own = layer_of(module)
        for line, name in imported_modules(f.read_text(), module):
            target = layer_of(name)
            if target is not None and target > own:
                offenders.append(f"{f.relative_to(root)}:{line} ({LAYERS[own]}) imports {name} ({LAYERS[target]})")
    return offenders


def import_graph(root: pathlib.Path = ROOT) -> dict[str, set[str]]:
    """Module -> the project modules it imports (a name that is an attribute counts as its module)."""
    modules = project_modules(root)
    known = {m.removesuffix(".__init__") for m in modules}
    graph: dict[str, set[str]] = {}
    for module, f in modules.items():
        me = module.removesuffix(".__init__")
        edges = graph.setdefault(me, set())
        for _, name in imported_modules(f.read_text(), module):
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != me:
                edges.add(name)
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (each sorted), by Tarjan's algorithm."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(cycles)


# ------------------------------------------------------------------------------------------------- the rules


def test_every_package_has_a_layer():
    dirs = package_dirs()
    assert sorted(dirs) == sorted(layer for layer in LAYERS if "." not in layer)
    for name, folder in dirs.items():
        assert list(folder.rglob("*.py")), f"no modules of {name} under {folder}"
    assert (dirs["psr_eval"] / "programs" / "__init__.py").is_file()


def test_pyproject_lists_every_package():
    # A folder with an __init__.py that `packages` omits works in an editable install but is missing from a wheel.
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join((name, *init.parent.relative_to(folder).parts))
        for name, folder in package_dirs().items()
        for init in folder.rglob("__init__.py")
    }
    assert found == listed, f"missing from pyproject: {sorted(found - listed)}; not packages: {sorted(listed - found)}"


def test_no_module_imports_a_layer_above_its_own():
    offenders = upward_imports()
    assert not offenders, "\n".join(offenders)


def test_no_import_cycle_between_modules():
    cycles = import_cycles(import_graph())
    assert not cycles, "\n".join(" <-> ".join(c) for c in cycles)


def test_entry_point_is_the_top_layer():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    module = scripts["psr"].split(":")[0]
    assert layer_of(module) == len(LAYERS) - 1, module


# ------------------------------------------------------------------------------------------------- the checker


def test_scanner_sees_lazy_relative_and_dynamic_imports():
    src = ("import os.path\n"
           "def f():\n    from psr_jax.x import y\n    import importlib\n    importlib.import_module('psr_eval.cli')\n"
           "from . import sibling\nfrom ..programs import demo\nfrom psr_eval import programs\n")
    assert [n for _, n in imported_modules(src, "psr_eval.sim.env")] == [
        "os.path", "psr_eval.sim.sibling", "psr_eval.programs.demo", "psr_eval.programs", "psr_jax.x.y", "importlib",
        "psr_eval.cli"]
    assert [n for _, n in imported_modules("from . import b\n", "psr_jax.data.__init__")] == ["psr_jax.data.b"]


def test_layers_rank_submodules_by_their_longest_prefix():
    assert [layer_of(m) for m in ("openpi_bridge.pi05", "psr_jax", "psr_train.run", "psr_eval.sim.env",
                                  "psr_eval.programs", "psr_eval.programs.cli", "psr_eval_x", "numpy")] == [
        0, 1, 2, 3, 4, 4, None, None]


def test_checker_finds_upward_imports_and_cycles(tmp_path):
    """A tree with one import of each forbidden kind: the checker names each, and only those."""
    (tmp_path / "pyproject.toml").write_text(
        '[tool.setuptools]\npackage-dir = { "openpi_bridge" = "ob", "psr_jax" = "pj", "psr_train" = "train", '
        '"psr_eval" = "eval" }\n')
    files = {
        "ob/__init__.py": "", "ob/a.py": "def f():\n    import psr_jax.b\n",  # lazy, one layer up
        "pj/__init__.py": "", "pj/b.py": "from psr_jax import c\n", "pj/c.py": "from psr_jax.b import x\n",
        "train/__init__.py": "", "train/t.py": "import importlib\nimportlib.import_module('psr_eval.sim')\n",
        "eval/__init__.py": "", "eval/sim.py": "from psr_eval import programs\nimport psr_train.t\n",
        "eval/programs/__init__.py": "", "eval/programs/cli.py": "import psr_eval.sim, psr_train, psr_jax\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    assert upward_imports(tmp_path) == [
        "ob/a.py:2 (openpi_bridge) imports psr_jax.b (psr_jax)",
        "train/t.py:2 (psr_train) imports psr_eval.sim (psr_eval)",
        "eval/sim.py:1 (psr_eval) imports psr_eval.programs (psr_eval.programs)",
    ]
    assert import_cycles(import_graph(tmp_path)) == [["psr_eval.sim", "psr_train.t"], ["psr_jax.b", "psr_jax.c"]]
