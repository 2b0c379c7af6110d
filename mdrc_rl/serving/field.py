"""``mdrc field``: SUMO as the field device of a recovery service, over the network.

Each cycle the field sends its detector readings (:func:`~mdrc_rl.serving.pipeline.reading_from`: the
observation, and the road loops when the service's defense reads them) to ``POST /cycle``, applies the phase the
service returns, and simulates the next decision interval. It runs as fast as the service answers, or at a fixed
rate (``rate_hz``: one cycle per 1/rate seconds of wall time, as a 1 Hz deployment would).

What a real field does when its recovery server is gone, this one does too: a cycle with no usable answer within
``timeout_ms`` (the server down, restarting, refusing, too slow) keeps the phases it shows (the controller's own
plan holds them) and counts as **unavailable**; the connection is opened again on the next cycle. The log says
per cycle how it went, and the summary gives decision availability (cycles answered with a decision), fallbacks
by cause, refusals, latency percentiles and the episode's traffic metrics.
"""

from __future__ import annotations

import asyncio
import statistics
import time
from collections import Counter

import torch

from mdrc_rl import keys
from mdrc_rl.serving.pipeline import reading_from


def percentile(values, q: float) -> float | None:
    """The ``q``-th percentile (0-100, nearest rank) of ``values``; None when there are none.

    Examples:
        >>> percentile([1.0, 2.0, 3.0, 4.0], 50), percentile([1.0, 2.0, 3.0, 4.0], 99), percentile([], 50)
        (2.0, 4.0, None)
    """
    ordered = sorted(values)
    if not ordered:
        return None
    rank = max(1, int(-(-q * len(ordered) // 100)))
    return ordered[min(rank, len(ordered)) - 1]


async def run_field(url: str, scenario, seed: int = 0, token: str | None = None, road_flows: bool = True,
                    rate_hz: float | None = None, timeout_ms: float = 1000.0, attack=None, progress: bool = False,
                    on_cycle=None, mutate=None, outage_hz: float | None = 1.0, **env) -> dict:  # fmt: skip
    """Run one episode of ``scenario`` with its phases from the service at ``url``; the summary (module docstring).

    Args:
        url: The service's base URL (``http://127.0.0.1:8765``).
        scenario: The city, as the service serves it.
        seed: SUMO seed.
        token: The service's token, when it has one.
        road_flows: Send the road loops (the default defense reads them).
        rate_hz: Cycles per wall-clock second (None: as fast as answered).
        timeout_ms: How long a cycle waits for its answer before the field keeps its phases.
        attack: An attack config or spec (``"mask_50"``) applied on the field side, between the sensors and the
            network; a failure attack's perfect detector flags travel as the reading's ``sensor_ok``.
        on_cycle: Called with each cycle's log entry (a dict).
        mutate: ``mutate(reading, cycle) -> reading`` (a dict to send instead), or ``bytes`` (sent first as the raw
            body, as a message garbled in transit; the reading itself is then sent again): the soak test's faults.
        outage_hz: A cycle with no answer lasts at least 1/outage_hz s of wall time (a deployment's cycle is 1 s:
            an accelerated run would otherwise count a server's restart in hundreds of cycles); None: no pause.
        **env: Settings of the field's :class:`~mdrc_rl.envs.TrafficSignalEnv`.
    """
    from tqdm.auto import tqdm

    from mdrc_rl.configs import option_from_spec
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.transforms import make_attack

    if isinstance(attack, str):
        attack = option_from_spec("attack", attack)
    attack_t = make_attack(attack, seed=seed) if attack is not None else None  # a bad attack fails before SUMO opens
    base = TrafficSignalEnv(scenario, seed=seed, road_flows=road_flows, **env)
    link = Link(url, token, timeout_ms, outage_hz)
    latency, log = [], []
    try:
        td = base.reset()
        phases = torch.zeros(base.n_agents, dtype=torch.long)
        await link.reset(seed)
        now = 0.0
        bar = tqdm(total=int(base.episode_seconds // base.decision_interval), disable=not progress, unit="cycle", desc="field")
        while True:
            started = time.perf_counter()
            seen = attack_t(td.clone()) if attack_t is not None else td
            entry = {"time": now}
            reading = reading_from(seen, now, road_flows, phases=phases.tolist())
            answer = await link.cycle(reading, mutate, entry, started)
            if answer is not None:
                phases = torch.tensor(answer, dtype=torch.long)
            ms = 1e3 * (time.perf_counter() - started)
            latency.append(ms)
            entry["ms"], entry["phases"] = ms, phases.tolist()
            log.append(entry)
            if on_cycle is not None:
                on_cycle(entry)
            td = base.step(td.set(keys.ACTION, phases))["next"]
            now += base.decision_interval
            bar.update(1)
            if bool(td.get(keys.DONE).all()):
                break
            if rate_hz:
                await asyncio.sleep(max(0.0, 1.0 / rate_hz - (time.perf_counter() - started)))
        bar.close()
        metrics = base.episode_metrics()
    finally:
        await link.close()
        base.close()
    return {**summary(link.counts, latency, log), "att": metrics["att"], "metrics": metrics}


def summary(counts: Counter, latency: list[float], log: list[dict]) -> dict:
    """A run's summary from its :class:`Link` counts, the latency of every cycle and the log."""
    cycles = counts["cycles"]
    return {
        "cycles": cycles,
        "availability": counts["answered"] / cycles if cycles else 0.0,
        "recovered": counts["recovered"],
        "fallbacks": {k.removeprefix("fallback_"): v for k, v in counts.items() if k.startswith("fallback_")},
        "refused": {k.removeprefix("refused_"): v for k, v in counts.items() if k.startswith("refused_")},
        "unavailable": counts["unavailable"],
        "latency_ms": {"p50": percentile(latency, 50), "p99": percentile(latency, 99), "max": max(latency, default=None),
                       "mean": statistics.fmean(latency) if latency else None},  # fmt: skip
        "log": log,
    }


class Link:
    """The field's side of the service: one ``/cycle`` exchange at a time, the connection opened again after a failure.

    ``counts`` gathers what happened: ``cycles``, ``answered``, ``recovered``, ``fallback_<cause>``,
    ``refused_<reason>`` and ``unavailable``.
    """

    def __init__(self, url: str, token: str | None = None, timeout_ms: float = 1000.0, outage_hz: float | None = 1.0) -> None:
        self.url, self.outage_hz = url, outage_hz
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.timeout_ms = timeout_ms
        self.counts: Counter = Counter()
        self.session = None

    def _open(self):
        import aiohttp

        if self.session is None or self.session.closed:
            self.session = aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=self.timeout_ms / 1e3))
        return self.session

    async def reset(self, seed: int) -> None:
        """``POST /reset {seed}``: a new run (an unreachable service is the run's first unavailable cycle)."""
        import aiohttp

        try:
            async with self._open().post(f"{self.url}/reset", json={"seed": int(seed)}, headers=self.headers) as r:
                if r.status != 200:
                    raise ValueError(f"the service refused the reset: {r.status} {await r.text()}")
        except (aiohttp.ClientError, asyncio.TimeoutError, ConnectionError):
            await self.close()

    async def cycle(self, reading: dict, mutate, entry: dict, started: float) -> list[int] | None:
        """Send one cycle's reading (through ``mutate``, as :func:`run_field` says); the phases answered, or None."""
        import aiohttp

        garbled = None
        if mutate is not None:
            changed = mutate(reading, self.counts["cycles"])
            garbled, reading = (changed, reading) if isinstance(changed, bytes) else (None, changed)
        self.counts["cycles"] += 1
        try:
            session = self._open()
            if garbled is not None:
                async with session.post(f"{self.url}/cycle", data=garbled, headers=self.headers) as r:
                    self.counts[f"refused_{(await r.json()).get('reason', r.status)}"] += 1
            async with session.post(f"{self.url}/cycle", json=reading, headers=self.headers) as r:
                body = await r.json()
                entry["status"] = r.status
            if r.status == 200:
                cause = body.get("fallback")
                self.counts["answered"] += 1
                self.counts[f"fallback_{cause}" if cause else "recovered"] += 1
                entry["fallback"] = cause
                entry["recommended"], entry["reasons"] = body.get("recommended"), body.get("reasons")
                return list(body["phases"])
            self.counts[f"refused_{body.get('reason', r.status)}"] += 1
            entry["error"] = body.get("error")
        except (aiohttp.ClientError, asyncio.TimeoutError, ConnectionError, ValueError) as err:
            self.counts["unavailable"] += 1
            entry["error"] = f"{type(err).__name__}: {err}"
            await self.close()
            if self.outage_hz:
                await asyncio.sleep(max(0.0, 1.0 / self.outage_hz - (time.perf_counter() - started)))
        return None

    async def close(self) -> None:
        if self.session is not None:
            await self.session.close()
        self.session = None
