"""Turn a fixed share of a routes file's vehicles into emergency vehicles.

Rule: a vehicle (``<vehicle>`` or ``<trip>``) becomes an emergency vehicle when
``unit_hash("emergency", id) < share`` (see :mod:`mdrc_rl.scenarios.selection`), so the
choice is deterministic, independent of file order, and nested across shares. Its type
``T`` is replaced by ``T_emergency``: a copy of ``T``'s attributes with
``vClass="emergency"`` and ``guiShape="emergency"`` (attributes ``T`` leaves unset take
SUMO's emergency-class defaults). No blue-light device is added, so emergency vehicles
obey the signals; the controller must give them way.

Examples:
    >>> root = ET.fromstring('<routes><vType id="pkw" length="4.3"/>'
    ...     '<trip id="3" type="pkw" depart="0" from="a" to="b"/></routes>')
    >>> n = apply_emergency_share(root, 0.5, purpose="demo")
    >>> [(child.tag, child.get("id"), child.get("type"), child.get("vClass")) for child in root]
    [('vType', 'pkw', None, None), ('vType', 'pkw_emergency', None, 'emergency'), ('trip', '3', 'pkw_emergency', None)]
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

from mdrc_rl.scenarios.selection import check_share, is_selected

EMERGENCY_PURPOSE = "emergency"
_DEFAULT_TYPE = "DEFAULT_VEHTYPE"


def apply_emergency_share(root: ET.Element, share: float, purpose: str = EMERGENCY_PURPOSE) -> int:
    """Retype the selected vehicles of a ``<routes>`` tree in place.

    Args:
        root: The parsed ``<routes>`` element.
        share: Target share in (0, 1).
        purpose: The hash salt; the default is the documented rule.

    Returns:
        The number of vehicles turned into emergency vehicles.
    """
    share = check_share(share, "emergency_share")
    types = {t.get("id"): t for t in root.findall("vType")}
    new_types: dict[str, ET.Element] = {}
    count = 0
    for element in root:
        if element.tag not in ("vehicle", "trip") or not is_selected(
            purpose, element.get("id"), share
        ):
            continue
        base = element.get("type", _DEFAULT_TYPE)
        if base not in types and base != _DEFAULT_TYPE:
            raise ValueError(f"vehicle {element.get('id')!r} has unknown type {base!r}")
        emergency_id = f"{base}_emergency"
        if emergency_id not in new_types:
            attrs = dict(types[base].attrib) if base in types else {}
            attrs.update(id=emergency_id, vClass="emergency", guiShape="emergency")
            new_types[emergency_id] = ET.Element("vType", attrs)
        element.set("type", emergency_id)
        count += 1
    # SUMO needs types defined before use: put the new ones after the last existing vType.
    position = max((i + 1 for i, child in enumerate(root) if child.tag == "vType"), default=0)
    for offset, vtype in enumerate(new_types.values()):
        vtype.tail = "\n    "
        root.insert(position + offset, vtype)
    return count
