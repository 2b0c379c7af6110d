"""Which package may import which, checked on the source with ``ast`` (function-level imports too).

- ``layout.py`` imports nothing from mdrc_rl and no torch / torchrl / SUMO: everything stands on it.
- ``transforms/`` and ``collectors/`` never import ``trainers`` (atomic writes live in ``io.py``).
- ``transforms/`` never imports ``envs`` (layout constants come from ``layout.py``).
- ``diffusion/`` is pure torch: no torchrl, no tensordict.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mdrc_rl"


def imported_modules(path: Path, root: Path = PACKAGE.parent) -> set[str]:
    """Every module ``path`` (under ``root``) imports, at any depth, relative imports resolved."""
    package = ".".join(path.relative_to(root).with_suffix("").parts)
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
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return found


def modules_under(folder: str) -> list[Path]:
    files = sorted((PACKAGE / folder).rglob("*.py"))
    assert files, f"no modules under mdrc_rl/{folder}"
    return files


def is_under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


RULES = [
    ("transforms", "mdrc_rl.trainers"),
    ("collectors", "mdrc_rl.trainers"),
    ("transforms", "mdrc_rl.envs"),
    ("diffusion", "torchrl"),
    ("diffusion", "tensordict"),
]


@pytest.mark.parametrize(("folder", "forbidden"), RULES, ids=[f"{f}-not-{x}" for f, x in RULES])
def test_package_does_not_import(folder, forbidden):
    offenders = {
        str(path.relative_to(PACKAGE.parent)): sorted(m for m in imported_modules(path) if is_under(m, forbidden))
        for path in modules_under(folder)
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_layout_imports_nothing_of_ours_and_no_heavy_library():
    imports = imported_modules(PACKAGE / "layout.py")
    heavy = ("mdrc_rl", "torch", "torchrl", "tensordict", "numpy", "libsumo", "traci", "sumolib")
    assert sorted(m for m in imports if any(is_under(m, h) for h in heavy)) == []


def test_the_checker_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "mdrc_rl" / "transforms"
    pkg.mkdir(parents=True)
    (pkg / "bad.py").write_text(
        "def f():\n    from mdrc_rl.trainers.checkpointing import x\n"
        "    from ..envs import topology\n    import mdrc_rl.envs.specs\n"
    )
    found = imported_modules(pkg / "bad.py", root=tmp_path)
    assert {"mdrc_rl.trainers.checkpointing", "mdrc_rl.envs", "mdrc_rl.envs.topology", "mdrc_rl.envs.specs"} <= found
