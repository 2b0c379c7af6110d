"""A real controller log as the field of the recovery service: open loop, the recommendations validated, not applied.

``replay_log`` sends one reading per step (15 s, the served city's decision interval) built from a log of
``mdrc_rl.data`` (the UDOT logs vendored in ``mdrc_rl/data/real``) to ``POST /cycle`` of a service that serves
one intersection (``mdrc serve --scenario grid1x1``), and logs what came back. Nothing is applied: the log's
own controller ran the signal; the service's phase answers are checked against the plan by the service (and
by the soak test, independently) and, where the log records phases (signal 7115), compared with what the
real controller showed.

A log measures less than a simulated city: vehicles crossing each lane's detector, no queue, no outgoing side.
Every feature the service reads (``pressure``, ``running``) is given the step's count of the channel (the
outgoing side of ``pressure``, unmeasured, is taken as 0); a channel no detector measures travels as a failed
sensor (``sensor_ok`` false), so the defense inpaints it. The service's defense must not need the road loops
(``defense.conservation=0``, ``silent_window=0``, ``floor=0``): a log has no entry loops.

Examples:
    >>> from mdrc_rl.data import SIGNAL_7115
    >>> steps = log_steps("udot_7115", 0.0, 60)
    >>> steps["counts"].shape, steps["phases"].shape, len(steps["valid"])
    (torch.Size([4, 12]), torch.Size([4]), 12)
    >>> reading_of(steps, 2, 2)["observation"][0][6]  # N_L (SB left) at 08:00:30: its count, as both features
    [4.0, 4.0]
    >>> steps["phases"].tolist()  # no phase event before 08:00:30; then NL_SL, then NT_ST
    [-1, -1, 3, 1]
"""

from __future__ import annotations

import asyncio
import time
from datetime import datetime

import torch

from mdrc_rl import keys
from mdrc_rl.serving.field import Link, summary

#: The step of a replay: the decision interval of every served city (s).
STEP_S = 15


def log_steps(name: str, start: datetime | float, seconds: int, step_s: int = STEP_S) -> dict:
    """A vendored log's window in steps: counts (S, 12), the valid channels (12,) and the layout phase shown (S,) or None.

    The phase is the layout phase (:func:`~mdrc_rl.data.observations.layout_phases`) green at the step's start,
    the last one shown while none is (a clearance); -1 before the first green.
    """
    from mdrc_rl.data import (
        MOVEMENT_MAPS,
        layout_phases,
        read_event_log,
        real_log_path,
        to_tensordict,
    )

    log = read_event_log(real_log_path(name))
    signal = MOVEMENT_MAPS[name.removeprefix("udot_")]
    td = to_tensordict(log, signal, start, seconds, bin_s=float(step_s))
    counts = td[keys.OBSERVATION][:, 0, :, 0]
    phases = None
    if keys.SIGNAL_STATE in td.keys(True):
        one_hot = layout_phases(td[keys.SIGNAL_STATE][:, 0], signal)
        shown, last = [], -1
        for row in one_hot:
            last = int(row.argmax()) if row.any() else last
            shown.append(last)
        phases = torch.tensor(shown)
    return {"counts": counts, "valid": [bool(v) for v in td[keys.VALID][0, 0]], "phases": phases, "signal": signal.signal}


def reading_of(steps: dict, step: int, n_features: int, step_s: int = STEP_S) -> dict:
    """The reading of one step: every feature the step's count, unmeasured channels flagged as failed sensors."""
    counts = steps["counts"][step].tolist()
    valid = steps["valid"]
    reading = {"time": float(step * step_s), "observation": [[[c if ok else 0.0] * n_features for c, ok in zip(counts, valid, strict=True)]]}
    if not all(valid):
        reading["sensor_ok"] = [list(valid)]
    return reading


async def replay_log(url: str, steps: dict, n_features: int = 2, token: str | None = None, rate_hz: float | None = None,
                     timeout_ms: float = 1000.0, mutate=None, outage_hz: float | None = 1.0, seed: int = 0,
                     progress: bool = False) -> dict:  # fmt: skip
    """Replay ``steps`` (:func:`log_steps`) through the service at ``url``; the summary of :func:`run_field` less the
    traffic metrics, plus ``agreement`` (the share of answered steps whose phase is the one the log's controller
    showed; None where the log has no phases)."""
    from tqdm.auto import tqdm

    link = Link(url, token, timeout_ms, outage_hz)
    latency, log, agree = [], [], []
    shown_by_log = steps["phases"]
    try:
        await link.reset(seed)
        for step in tqdm(range(steps["counts"].shape[0]), disable=not progress, unit="cycle", desc="log"):
            started = time.perf_counter()
            entry = {"time": float(step * STEP_S)}
            reading = reading_of(steps, step, n_features)
            answer = await link.cycle(reading, mutate, entry, started)
            ms = 1e3 * (time.perf_counter() - started)
            latency.append(ms)
            entry["ms"] = ms
            if answer is not None:
                entry["phases"] = answer
                if shown_by_log is not None and int(shown_by_log[step]) >= 0:
                    agree.append(answer[0] == int(shown_by_log[step]))
            log.append(entry)
            if rate_hz:
                await asyncio.sleep(max(0.0, 1.0 / rate_hz - (time.perf_counter() - started)))
    finally:
        await link.close()
    out = summary(link.counts, latency, log)
    out["agreement"] = sum(agree) / len(agree) if agree else None
    return out
