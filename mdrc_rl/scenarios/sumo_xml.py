"""Small helpers for SUMO XML files: writing them, and checking a city's before SUMO reads them.

Examples:
    >>> format_number(-400.0), format_number(2.5), format_number(3)
    ('-400', '2.5', '3')
"""

from __future__ import annotations

import gzip
import xml.etree.ElementTree as ET
import xml.parsers.expat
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


def check_city_xml(path: str | Path, what: str, root: str | None = None) -> None:
    """Refuse a file SUMO would fail on or read otherwise than the plan reader: checked in one pass.

    SUMO's files carry no DTD (SUMO checks them against its XSD schemas); a ``<!DOCTYPE>``
    can only declare entities, which SUMO's parser and Python's expand differently (or not at
    all), so it is refused rather than trusted.

    Args:
        path: The file (``.gz`` is read as gzip, as SUMO does).
        what: What the file is to the city, for the message (``network``, ``demand file``).
        root: The root element expected (``net`` for a network); None: any.

    Raises:
        ValueError: The file cannot be read, is not well-formed XML, declares a DTD, or has
            another root; the message names the file and what is wrong.

    Examples:
        >>> import tempfile
        >>> bad = Path(tempfile.mkdtemp()) / "x.net.xml"
        >>> _ = bad.write_text('<!DOCTYPE net [<!ENTITY e "x">]><net>&e;</net>')
        >>> check_city_xml(bad, "network", root="net")
        Traceback (most recent call last):
        ...
        ValueError: network .../x.net.xml declares a DTD (<!DOCTYPE net ...>); SUMO's files carry none: remove it
    """
    path = Path(path)
    parser = xml.parsers.expat.ParserCreate()
    found: list[str] = []

    def doctype(name, *_):
        raise ValueError(f"{what} {path} declares a DTD (<!DOCTYPE {name} ...>); SUMO's files carry none: remove it")

    def first_element(name, _attrs):
        found.append(name)
        parser.StartElementHandler = None

    parser.StartDoctypeDeclHandler = doctype
    parser.StartElementHandler = first_element
    opener = gzip.open if path.name.endswith(".gz") else open
    try:
        with opener(path, "rb") as fh:
            parser.ParseFile(fh)
    except xml.parsers.expat.ExpatError as err:
        raise ValueError(f"{what} {path} is not well-formed XML ({err})") from None
    except (OSError, EOFError) as err:
        raise ValueError(f"{what} {path} cannot be read ({err})") from None
    if root is not None and found[:1] != [root]:
        raise ValueError(f"{what} {path} has root element <{found[0] if found else ''}>; expected <{root}>")
