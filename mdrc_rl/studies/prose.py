"""The reports' prose: Markdown templates in ``studies/templates/``, one per report, values filled in.

A template is the report's text with ``$name`` / ``${name}`` where a value goes (``$$`` is a
dollar sign); :func:`prose` fills them and returns the page's lines. Editing what a page
says is editing its template, not Python strings.

Examples:
    >>> prose("baselines", command="mdrc baselines", machine="x86_64", system="Linux", python="3.11.7")[0]
    '# Rule-based baselines on every scenario (SUMO)'
"""

from __future__ import annotations

import string
from importlib import resources


def prose(name: str, **values) -> list[str]:
    """The lines of template ``name`` with ``values`` filled in.

    Raises:
        KeyError: the template names a value that was not given.
        ValueError: the template has a stray ``$``.
    """
    text = (resources.files("mdrc_rl.studies") / "templates" / f"{name}.md").read_text(encoding="utf-8")
    return string.Template(text).substitute(values).split("\n")[:-1]
