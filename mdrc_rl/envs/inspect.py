"""What the env made of a city's signals: each signal's 12 movement channels and its phases.

The layout (``mdrc_rl/layout.py``): per intersection, channels W, E, N, S (the approach, found
from the incoming lane's compass heading) x L, T, R (the turn, from the change of heading
between incoming and outgoing lane); a channel exists where a controlled link serves that
movement. A link that fits no channel is listed under ``unmapped`` with its lanes, so nothing
is dropped silently. Phases are the benchmark phases (``WT_ET`` = W and E straight, ...); a
phase that gives green to no existing channel is unavailable at that signal. A signal the
env cannot control (``env.unmapped_signals``, see
:func:`~mdrc_rl.envs.topology.mapping_problem`) carries its reason under ``problem`` and is
shown as ``not mapped``. ``docs/channel_mapping.md`` explains the mapping.

Examples:
    >>> row = {"tls": "J1", "channels": {"W_T": ["w_0"], "E_T": ["e_0"]}, "unmapped": [],
    ...        "phases": {"WT_ET": ["W_T", "E_T"], "NT_ST": []}}
    >>> print(format_signals([row]))
    signal J1: 2 of 12 channels
      W_T  w_0
      E_T  e_0
      phases: WT_ET -> W_T E_T | NT_ST -> (unavailable)
    >>> print(format_signals([{**row, "tls": "J2", "problem": "it controls no links"}]))
    signal J2: not mapped: it controls no links
      W_T  w_0
      E_T  e_0
      phases: WT_ET -> W_T E_T | NT_ST -> (unavailable)
"""

from __future__ import annotations

from mdrc_rl.layout import CHANNEL_NAMES, phase_channels


def describe_signals(env) -> list[dict]:
    """Per signal of a :class:`~mdrc_rl.envs.TrafficSignalEnv`: channels and lanes, unmapped links, phases.

    Each row is ``{"tls", "channels", "unmapped", "phases"}``, plus ``"problem"`` (the
    reason) for a signal listed in ``env.unmapped_signals``; a listed signal that has no
    topology in ``env.topologies`` gets a row with just its reason.
    """
    problems = dict(getattr(env, "unmapped_signals", None) or {})
    rows = []
    for topology in env.topologies:
        channels = {CHANNEL_NAMES[c]: list(topology.channel_in_lanes[c]) for c in range(len(CHANNEL_NAMES))
                    if topology.valid[c]}  # fmt: skip
        unmapped = sorted({f"link {i}: {lane}" for i, (lane, channel) in
                           enumerate(zip(topology.link_in_lane, topology.link_channel, strict=True))
                           if lane and channel < 0})  # fmt: skip
        phases = {name: [CHANNEL_NAMES[c] for c in phase_channels(name) if topology.valid[c]] for name in env.phase_names}
        row = {"tls": topology.tls_id, "channels": channels, "unmapped": unmapped, "phases": phases}
        if topology.tls_id in problems:
            row["problem"] = problems.pop(topology.tls_id)
        rows.append(row)
    for tls, reason in sorted(problems.items()):
        rows.append({"tls": tls, "channels": {}, "unmapped": [], "phases": {}, "problem": reason})
    return rows


def format_signals(rows: list[dict]) -> str:
    """The rows of :func:`describe_signals` as text, one block per signal."""
    lines = []
    for row in rows:
        if row.get("problem"):
            lines.append(f"signal {row['tls']}: not mapped: {row['problem']}")
        else:
            lines.append(f"signal {row['tls']}: {len(row['channels'])} of {len(CHANNEL_NAMES)} channels")
        for name, lanes in row["channels"].items():
            lines.append(f"  {name:<4} {' '.join(lanes)}")
        for link in row["unmapped"]:
            lines.append(f"  unmapped {link} (no movement channel fits its headings)")
        phases = " | ".join(f"{p} -> {' '.join(c) if c else '(unavailable)'}" for p, c in row["phases"].items())
        if phases:
            lines.append(f"  phases: {phases}")
    return "\n".join(lines)


def mapping_summary(rows: list[dict]) -> dict:
    """How many signals of :func:`describe_signals` rows mapped, which were skipped and why, and their channel counts.

    ``channels`` counts the mapped signals by how many of the 12 channels they have.

    Examples:
        >>> mapping_summary([{"tls": "J1", "channels": {"W_T": [], "E_T": []}}, {"tls": "J2", "channels": {}, "problem": "no links"}])
        {'signals': 2, 'mapped': 1, 'skipped': {'J2': 'no links'}, 'channels': {'2': 1}, 'valid_channels': 2}
    """
    mapped = [r for r in rows if not r.get("problem")]
    counts: dict[int, int] = {}
    for r in mapped:
        counts[len(r["channels"])] = counts.get(len(r["channels"]), 0) + 1
    return {"signals": len(rows), "mapped": len(mapped), "skipped": {r["tls"]: r["problem"] for r in rows if r.get("problem")},
            "channels": {str(k): v for k, v in sorted(counts.items())}, "valid_channels": sum(len(r["channels"]) for r in mapped)}  # fmt: skip


def city_mapping(path: str) -> dict:
    """Build the env of a city's files with unmappable signals skipped, reset it, and return its :func:`mapping_summary`.

    Opens libsumo's one simulation of this process, and closes it: run it in a process of its own.

    Raises:
        ValueError: the env refuses the city (the message is the env's).
    """
    import warnings

    from mdrc_rl.envs.simulation import SumoError
    from mdrc_rl.envs.traffic_signal_env import TrafficSignalEnv
    from mdrc_rl.scenarios import load_scenario

    with warnings.catch_warnings():  # the skipped signals are in the summary, with their reasons
        warnings.simplefilter("ignore")
        env = TrafficSignalEnv(load_scenario(str(path)), unmappable="skip")
    try:
        env.reset()
        return mapping_summary(describe_signals(env))
    except SumoError as err:  # SUMO failed on the files once running: a city to draw again
        raise ValueError(str(err)) from err
    finally:
        env.close()
