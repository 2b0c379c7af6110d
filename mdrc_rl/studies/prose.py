"""The reports' prose: Markdown templates in ``studies/templates/``, one per report, values filled in.

A template is the report's text with ``$name`` / ``${name}`` where a value goes (``$$`` is a
dollar sign). Marker lines ``<!-- block: name -->`` cut it into named blocks: the text before
the first marker is the page's intro (block ``""``); a block runs from the line after its
marker to the next marker, blank lines included (a block ending in a blank line ends its
paragraph before what the code puts next). :func:`prose` fills one block and returns its
lines; :func:`phrase` returns a block as one line (its lines joined by spaces), for a sentence
inside a list item or a table cell. Editing what a page says is editing its template: the code
picks a block and formats the numbers it fills in, nothing more. A call names its template and
block by literals (or ``"a" if cond else "b"``): ``tests/test_prose.py`` checks that every call
names a block that exists and that every block is filled by some report.

Examples:
    >>> template = "# A report\\n\\nMade by `$command`.\\n<!-- block: verdict -->\\n- $city: ${verdict}.\\n"
    >>> sorted(blocks(template))
    ['', 'verdict']
    >>> fill(template, "verdict", {"city": "jinan_1", "verdict": "met"})
    ['- jinan_1: met.']
    >>> fill(template, "verdict", {"city": "jinan_1"})
    Traceback (most recent call last):
    ...
    KeyError: "block 'verdict' needs $verdict, which was not given (given: ['city'])"
    >>> fill("Costs 5 $ a day.\\n", "", {})
    Traceback (most recent call last):
    ...
    ValueError: block '': Invalid placeholder in string: ... (a dollar sign is written $$)
    >>> prose("baselines", command="mdrc baselines", machine="x86_64", system="Linux", python="3.11.7")[0]
    '# Rule-based baselines on every scenario (SUMO)'
"""

from __future__ import annotations

import functools
import re
import string
from importlib import resources

#: A line that starts a block: ``<!-- block: name -->``.
MARKER = re.compile(r"^<!-- block: (\w+) -->\n", re.MULTILINE)


def blocks(text: str) -> dict[str, str]:
    """Block name -> its text, of a template's ``text`` (``""``: the text before the first marker).

    Raises:
        ValueError: two blocks of the same name.
    """
    parts = MARKER.split(text)
    out = {"": parts[0]}
    for name, body in zip(parts[1::2], parts[2::2], strict=True):
        if name in out:
            raise ValueError(f"two blocks named {name!r}")
        out[name] = body
    return out


def fill(text: str, block: str, values: dict) -> list[str]:
    """The lines of ``block`` of the template ``text`` with ``values`` filled in.

    Raises:
        KeyError: no such block, or the block names a value that was not given.
        ValueError: the block has a ``$`` that is neither ``$$`` nor a value's name.
    """
    found = blocks(text)
    if block not in found:
        raise KeyError(f"no block {block!r}; the template has {sorted(found)}")
    try:
        filled = string.Template(found[block]).substitute(values)
    except KeyError as missing:
        raise KeyError(f"block {block!r} needs ${missing.args[0]}, which was not given (given: {sorted(values)})") from None
    except ValueError as stray:  # "Invalid placeholder in string: line 2, col 5"
        raise ValueError(f"block {block!r}: {stray} (a dollar sign is written $$)") from None
    return filled.removesuffix("\n").split("\n")


@functools.cache
def template(report: str) -> str:
    """The text of ``studies/templates/<report>.md``."""
    return (resources.files("mdrc_rl.studies") / "templates" / f"{report}.md").read_text(encoding="utf-8")


def prose(report: str, block: str = "", /, **values) -> list[str]:
    """The lines of ``block`` of the template of ``report`` (default: its intro) with ``values`` filled in.

    Raises:
        KeyError: no such block, or it names a value that was not given (the message says which template).
        ValueError: the block has a stray ``$``.
    """
    try:
        return fill(template(report), block, values)
    except (KeyError, ValueError) as error:
        raise type(error)(f"template {report}.md: {error.args[0]}") from None


def phrase(report: str, block: str, /, **values) -> str:
    """Block ``block`` of the template of ``report``, filled in, as one line (its lines joined by spaces)."""
    return " ".join(prose(report, block, **values))
