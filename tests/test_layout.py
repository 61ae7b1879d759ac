"""The package's layout (docs/design.md, *Layout*), read from the source with ``ast``: no import
runs up a floor, inference never reaches the simulator or the research tools, the root stays
small, modules stay short, and modules use each other's public names only.

    .venv/bin/python -m pytest tests/test_layout.py
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "kittishape"

# floors, lowest first: a module may import its own floor and those below, never one above
FLOORS: list[set[str]] = [
    {"errors", "progress", "settings"},
    {"formats"},
    {"geometry"},
    {"neighbours", "native"},
    {"datasets", "tracking", "ops", "sim"},  # sim beside datasets
    {"loss", "model"},
    {"methods"},
    {"metrics"},
    {"run"},
    {"products"},  # a finished run's fused shapes, meshes, scores, exports (issue 20)
    {"figures"},
    {"research"},
    {"cli", ""},  # "": the package's __init__ (the public API)
]
FLOOR = {part: i for i, parts in enumerate(FLOORS) for part in parts}
# what `complete`, `consistency` and `report` run on: never the simulator or the research tools
INFERENCE = {"errors", "progress", "settings", "formats", "geometry", "neighbours", "native",
             "tracking", "ops", "loss", "model", "methods", "metrics", "run", "products",
             "figures",
             "datasets.kitti_tracking", "datasets.pcn"}
# the training data sets are made by the simulator (datasets/ and sim/ share a floor)
NOT_INFERENCE = {"datasets.simcars", "datasets.meshes"}
MAX_ROOT_MODULES = 8  # besides __init__.py
MAX_LINES = 500


def _modules() -> dict[str, Path]:
    """Dotted name below ``kittishape`` ("" for the package itself) → file."""
    out = {}
    for root, prefix in ((PACKAGE, ""), (REPO / "cli", "cli.")):
        for p in sorted(root.rglob("*.py")):
            rel = p.relative_to(root).with_suffix("")
            parts = [x for x in rel.parts if x != "__init__"]
            name = prefix + ".".join(parts) if parts else prefix.rstrip(".")
            out[name] = p
    return out


MODULES = _modules()


def _imports(path: Path, name: str) -> list[tuple[str, str, int]]:
    """(imported module below kittishape, the names it imports, line) for every import of the
    package in a file, function-level and TYPE_CHECKING ones included."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name.split(".")[:-1] if path.name != "__init__.py" else name.split(".")
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, "", node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the file's package
                base = package[:len(package) - node.level + 1] if node.level > 1 else package
                mod = ".".join(["kittishape", *[b for b in base if b], *(
                    [node.module] if node.module else [])])
            else:
                mod = node.module or ""
            for a in node.names:
                out.append((mod, a.name, node.lineno))
    result = []
    for mod, what, line in out:
        if mod == "kittishape" and what:  # `from kittishape import progress`
            mod, what = f"kittishape.{what}", ""
        if mod == "kittishape" or mod.startswith("kittishape."):
            result.append((mod.removeprefix("kittishape").lstrip("."), what, line))
    return result


def _part(name: str) -> str:
    """The floor-defining part of a dotted name: its first component."""
    return name.split(".")[0] if name else ""


def _resolve(target: str) -> str:
    """An imported dotted name → the module it is in (``ops.fps.gather_points`` → ``ops.fps``)."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target


GRAPH = {name: sorted({_resolve(t) for t, _, _ in _imports(p, name)} - {name})
         for name, p in MODULES.items()}


def test_every_module_has_a_floor():
    assert sorted({_part(n) for n in MODULES} - FLOOR.keys()) == []


def test_no_import_runs_up_a_floor():
    bad = [f"{name} ({FLOOR[_part(name)]}) imports {t} ({FLOOR[_part(t)]}), line {line}"
           for name, p in MODULES.items() for t, _, line in _imports(p, name)
           if FLOOR[_part(_resolve(t))] > FLOOR[_part(name)]]
    assert bad == []


def _inference(name: str) -> bool:
    return name not in NOT_INFERENCE and (_part(name) in INFERENCE or name in INFERENCE)


def test_inference_never_reaches_the_simulator_or_research():
    """Transitively: from any inference module, no chain of imports reaches sim/ or research/."""
    bad = []
    for start in (n for n in MODULES if _inference(n)):
        seen, todo, via = {start}, [start], {start: None}
        while todo:
            m = todo.pop()
            for t in GRAPH[m]:
                if t not in seen:
                    seen.add(t)
                    via[t] = m
                    todo.append(t)
        for hit in sorted(t for t in seen if _part(t) in {"sim", "research"}):
            chain = [hit]
            while via[chain[-1]] is not None:
                chain.append(via[chain[-1]])
            bad.append(" <- ".join(chain))
            break
    assert bad == []


def test_no_cycles_between_packages_of_a_floor():
    edges = {(_part(a), _part(b)) for a, ts in GRAPH.items() for b in ts
             if _part(a) != _part(b)}
    assert sorted((a, b) for a, b in edges if (b, a) in edges) == []


def test_the_root_holds_few_modules():
    root = sorted(p.name for p in PACKAGE.glob("*.py") if p.name != "__init__.py")
    assert len(root) <= MAX_ROOT_MODULES, root


def test_modules_are_short_or_say_why():
    long = []
    for name, p in MODULES.items():
        n = len(p.read_text(encoding="utf-8").splitlines())
        doc = ast.get_docstring(ast.parse(p.read_text(encoding="utf-8"))) or ""
        if n > MAX_LINES and "longer than" not in doc:
            long.append(f"{name}: {n} lines")
    assert long == []


def test_modules_import_each_others_public_names_only():
    bad = [f"{name} imports {what} from {t}, line {line}"
           for name, p in MODULES.items() for t, what, line in _imports(p, name)
           if what.startswith("_") and _resolve(t) != name]
    assert bad == []


@pytest.mark.parametrize("module", ["kittishape", "kittishape.run.batch", "kittishape.cli.main"])
def test_the_graph_sees_the_real_imports(module):
    """The checker itself: it finds the imports that are there (a broken parse would pass
    every test above)."""
    name = module.removeprefix("kittishape").lstrip(".")
    assert GRAPH[name], name
    if name == "run.batch":
        assert {"run.pipeline", "run.sequence", "errors"} <= set(GRAPH[name])
