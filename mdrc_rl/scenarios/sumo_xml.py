"""Small helpers for writing SUMO XML files.

Examples:
    >>> format_number(-400.0), format_number(2.5), format_number(3)
    ('-400', '2.5', '3')
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path


def format_number(value: float) -> str:
    """Shortest exact text for a number, without a trailing ``.0``."""
    value = float(value)
    return str(int(value)) if value.is_integer() else repr(value)


def write_xml(root: ET.Element, path: str | Path) -> Path:
    """Write an element tree, indented, with an XML declaration."""
    ET.indent(root, space="    ")
    path = Path(path)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path
