"""The reports' prose templates: every block is used, every use names a block, errors say what is wrong."""

from __future__ import annotations

import ast
from importlib import resources
from pathlib import Path

import pytest

from mdrc_rl.studies import prose as prose_module
from mdrc_rl.studies.prose import blocks, fill, phrase, prose

STUDIES = Path(prose_module.__file__).parent
TEMPLATES = STUDIES / "templates"


def _names(node: ast.expr) -> list[str]:
    """The strings an argument can be: a literal, or either literal of ``a if cond else b``."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if isinstance(node, ast.IfExp):
        return _names(node.body) + _names(node.orelse)
    raise AssertionError(f"line {node.lineno}: a template or block named by an expression ({ast.unparse(node)}); "
                         "name it with a literal so this test can check it")  # fmt: skip


def _uses() -> dict[tuple[str, str], list[str]]:
    """(template, block) -> where the studies' modules fill it (``prose(...)`` / ``phrase(...)`` calls)."""
    out: dict = {}
    for path in sorted(STUDIES.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("prose", "phrase"):
                if path.name == "prose.py":
                    continue  # phrase's own call of prose
                reports = _names(node.args[0])
                names = _names(node.args[1]) if len(node.args) > 1 else [""]
                for report in reports:
                    for block in names:
                        out.setdefault((report, block), []).append(f"{path.name}:{node.lineno}")
    return out


def _blocks() -> set[tuple[str, str]]:
    return {(path.stem, name) for path in sorted(TEMPLATES.glob("*.md")) for name in blocks(path.read_text(encoding="utf-8"))}


def test_every_use_names_an_existing_block():
    missing = {use: where for use, where in _uses().items() if use not in _blocks()}
    assert not missing, f"prose(...) calls naming no template block: {missing}"


def test_every_block_is_used():
    unused = sorted(_blocks() - set(_uses()))
    assert not unused, f"template blocks no report fills (delete them or use them): {unused}"


def test_templates_are_package_data():
    found = {p.name for p in (resources.files("mdrc_rl.studies") / "templates").iterdir()}
    assert found >= {p.name for p in TEMPLATES.glob("*.md")}
    assert not [p for p in TEMPLATES.rglob("*") if p.is_dir()], "pyproject's package-data takes studies/templates/*.md only"


def test_blocks_and_fill():
    text = "# Title\n\nBy $who.\n\n<!-- block: verdict -->\n- $city: ${verdict}; $$5.\n<!-- block: end -->\nBye.\n"
    assert blocks(text) == {"": "# Title\n\nBy $who.\n\n", "verdict": "- $city: ${verdict}; $$5.\n", "end": "Bye.\n"}
    assert fill(text, "", {"who": "us"}) == ["# Title", "", "By us.", ""]
    assert fill(text, "verdict", {"city": "jinan_1", "verdict": "met"}) == ["- jinan_1: met; $5."]


def test_errors_say_what_is_wrong():
    text = "<!-- block: a -->\nok $x\n<!-- block: b -->\n5 $ and more\n"
    with pytest.raises(KeyError, match=r"block 'a' needs \$x, which was not given"):
        fill(text, "a", {"y": 1})
    with pytest.raises(ValueError, match=r"block 'b': Invalid placeholder.*a dollar sign is written \$\$"):
        fill(text, "b", {})
    with pytest.raises(KeyError, match="no block 'c'"):
        fill(text, "c", {})
    with pytest.raises(ValueError, match="two blocks named 'a'"):
        blocks(text + "<!-- block: a -->\nagain\n")
    with pytest.raises(KeyError, match=r"template baselines\.md: .*needs \$command"):
        prose("baselines")
    with pytest.raises(KeyError, match=r"template baselines\.md: no block 'nope'"):
        phrase("baselines", "nope")


def test_phrase_is_one_line():
    assert phrase("recovery_report", "gap", city="jinan_1", controller="fixed_time", attack="Gaussian 3.5", gap="+1.0%") == \
        "jinan_1, fixed_time, Gaussian 3.5: +1.0%"  # fmt: skip
    assert phrase("recovery_report", "trained_on", model="jinan_2", transfers="t") == \
        "The defense's model was trained on jinan_2 only (`mdrc train-recovery --scenario jinan_2`), so t."  # fmt: skip


def test_the_blind_report_finds_its_missed_failure_verdicts():
    """blind_report adds "why the detectors miss" when a verdict holds both words: its blocks must keep them."""
    for block in ("detector", "perfect_detector", "oracle_detector"):
        assert "detector" in phrase("blind_report", block, recall="1", precision="1", attack="a")
    for block in ("missed", "missed_by"):
        assert "missed" in phrase("blind_report", block, by="1%")
