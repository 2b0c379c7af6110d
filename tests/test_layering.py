"""Which part of mdrc_rl may import which: one order of layers, checked on the source with ``ast``.

The rules (docs/contributing.md has the map and the reasons):

- Every module belongs to one layer of :data:`LAYERS`, listed bottom first. A module may import
  modules of its own layer and of the layers below it, never one above: not at the top of a
  file, not inside a function (a deferred import is still a dependency), not by way of
  another module (the check follows imports transitively, so it names the chain).
- No two layers import each other, so the drawing of the imports has no circle across layers.
- ``studies`` (the paper's reports and the demos) is a leaf: only ``cli`` reaches it, by name.
- ``layout.py``, ``keys.py`` and ``limits.py`` import nothing from mdrc_rl and no heavy library.
- ``diffusion/`` is pure torch: no torchrl, no tensordict.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mdrc_rl"

#: The layers, bottom first: a module imports only its own layer and those before it.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("keys", "layout", "limits", "io", "phases", "checkpoint_checks"),
    ("configs",),
    ("data",),
    ("scenarios",),
    ("envs", "testing"),
    ("diffusion",),
    ("controllers",),
    ("transforms",),
    ("runs",),
    ("collectors",),
    ("trainers",),
    ("serving",),
    ("studies",),
    ("__init__", "cli"),
)
#: A module's layer by its first name under mdrc_rl (``mdrc_rl.runs.grid`` -> ``runs``).
LAYER_OF = {part: i for i, parts in enumerate(LAYERS) for part in parts}


def module_name(path: Path, root: Path = PACKAGE.parent) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path, root: Path = PACKAGE.parent, known: set[str] | None = None) -> set[str]:
    """Every module ``path`` (under ``root``) imports, at any depth, relative imports resolved.

    ``from pkg import name`` counts as importing ``pkg.name`` when that is a module of
    ``known`` (so ``from mdrc_rl import keys`` is an import of ``mdrc_rl.keys``, not of the
    package's ``__init__``), and as importing ``pkg`` otherwise.
    """
    package = module_name(path, root)
    if path.name != "__init__.py":
        package = package.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            subs = {f"{base}.{alias.name}" for alias in node.names}
            modules = {s for s in subs if known is None or s in known}
            found.update(modules)
            if known is None or len(modules) < len(subs):
                found.add(base)
    return found


def import_graph(root: Path = PACKAGE.parent) -> dict[str, set[str]]:
    """Module -> the mdrc_rl modules it imports (names resolved to the nearest module that exists)."""
    files = {module_name(p, root): p for p in sorted((root / "mdrc_rl").rglob("*.py"))}
    known = set(files)

    def nearest(name: str) -> str | None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, path in files.items():
        targets = {nearest(m) for m in imported_modules(path, root, known) if m.split(".")[0] == "mdrc_rl"}
        graph[name] = {t for t in targets if t is not None and t != name}
    return graph


def layer(module: str) -> int:
    first = module.split(".")[1] if "." in module else "__init__"
    if first not in LAYER_OF:
        raise KeyError(f"{module} is in no layer: add mdrc_rl/{first} to LAYERS (tests/test_layering.py) and to "
                       f"docs/contributing.md")  # fmt: skip
    return LAYER_OF[first]


def upward_chains(graph: dict[str, set[str]]) -> list[str]:
    """Every chain of imports from a module that reaches a module of a higher layer, shortest first."""
    out = []
    for start in sorted(graph):
        seen, frontier = {start: [start]}, [start]
        while frontier:
            nxt = []
            for m in frontier:
                for t in sorted(graph[m]):
                    if t in seen:
                        continue
                    seen[t] = [*seen[m], t]
                    if layer(t) > layer(start):
                        out.append(" -> ".join(seen[t]))
                    else:
                        nxt.append(t)
            frontier = nxt
    return out


def test_every_module_is_in_a_layer():
    for module in import_graph():
        layer(module)


def test_no_module_reaches_a_layer_above_its_own_even_transitively():
    chains = upward_chains(import_graph())
    direct = [c for c in chains if c.count(" -> ") == 1]
    assert direct == [], "imports of a layer above:\n" + "\n".join(direct)
    assert chains == [], "chains reaching a layer above:\n" + "\n".join(chains[:20])


def test_no_circle_across_layers():
    graph = import_graph()
    pairs = {(layer(a), layer(b)) for a, targets in graph.items() for b in targets if layer(a) != layer(b)}
    circles = sorted((LAYERS[a], LAYERS[b]) for a, b in pairs if (b, a) in pairs and a < b)
    assert circles == []


def test_studies_are_a_leaf():
    graph = import_graph()
    importers = sorted(a for a, targets in graph.items() for b in targets
                       if b.startswith("mdrc_rl.studies") and not a.startswith("mdrc_rl.studies"))  # fmt: skip
    assert importers == []  # cli finds them through mdrc_rl.studies.registry by name, importlib only


@pytest.mark.parametrize("module", ["layout.py", "keys.py", "limits.py"])
def test_bottom_modules_import_nothing_of_ours_and_no_heavy_library(module):
    imports = imported_modules(PACKAGE / module)
    heavy = ("mdrc_rl", "torch", "torchrl", "tensordict", "numpy", "libsumo", "traci", "sumolib")
    assert sorted(m for m in imports if any(m == h or m.startswith(h + ".") for h in heavy)) == []


@pytest.mark.parametrize("forbidden", ["torchrl", "tensordict"])
def test_diffusion_is_pure_torch(forbidden):
    offenders = {str(p.relative_to(PACKAGE)): sorted(m for m in imported_modules(p) if m.split(".")[0] == forbidden)
                 for p in sorted((PACKAGE / "diffusion").rglob("*.py"))}  # fmt: skip
    assert {k: v for k, v in offenders.items() if v} == {}


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = tmp_path / "mdrc_rl" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return tmp_path


def test_the_checker_sees_function_level_relative_and_transitive_imports(tmp_path):
    root = _tree(tmp_path, {
        "__init__.py": "", "keys.py": "", "envs/__init__.py": "", "envs/specs.py": "",
        "trainers/__init__.py": "", "trainers/fit.py": "",
        "transforms/__init__.py": "", "transforms/bad.py": "def f():\n    from ..envs import specs\n    from mdrc_rl import keys\n",
        # a transform that reaches the trainers only through an env module
        "transforms/sly.py": "from mdrc_rl.envs import helper\n",
        "envs/helper.py": "def g():\n    import mdrc_rl.trainers.fit\n",
    })  # fmt: skip
    graph = import_graph(root)
    assert graph["mdrc_rl.transforms.bad"] == {"mdrc_rl.envs.specs", "mdrc_rl.keys"}
    chains = upward_chains(graph)
    assert "mdrc_rl.envs.helper -> mdrc_rl.trainers.fit" in chains
    assert "mdrc_rl.transforms.sly -> mdrc_rl.envs.helper -> mdrc_rl.trainers.fit" in chains
