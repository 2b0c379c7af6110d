"""The recovery service (``mdrc_rl.serving``): the in-process pipeline reproduces the closed loop, and the HTTP
service answers every cycle (within its deadline, with the safe fallback when the recovery is slow, busy or fails),
refuses bad input with a clear error and stays up, and counts all of it in its metrics."""

from __future__ import annotations

import asyncio
import json
import time

import pytest
import torch

pytest.importorskip("aiohttp")

from aiohttp.test_utils import TestClient, TestServer  # noqa: E402

from mdrc_rl import keys  # noqa: E402
from mdrc_rl.serving.app import RecoveryService, check_binding  # noqa: E402
from mdrc_rl.serving.pipeline import RecoveryPipeline, reading_from  # noqa: E402

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def pipeline_factory():
    made = []

    def make(**kwargs):
        pipe = RecoveryPipeline("grid2x2", "advanced_max_pressure", "mdrc", episode_seconds=300, **kwargs)
        made.append(pipe)
        return pipe

    return make


def test_the_pipeline_driven_by_the_env_runs_the_closed_loop_run_episode_runs():
    """Readings from SUMO through the pipeline, its validated phases back into SUMO: the ATT of the same episode
    run in process (the defense is the default, reading the road loops), to the bit."""
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.runs.episode import run_episode

    reference = run_episode("grid2x2", "advanced_max_pressure", 0, defense="mdrc", progress=False, episode_seconds=300)
    pipe = RecoveryPipeline("grid2x2", "advanced_max_pressure", "mdrc", episode_seconds=300)
    env = TrafficSignalEnv("grid2x2", seed=0, road_flows=pipe.road_flows, episode_seconds=300)
    try:
        td, now, overridden = env.reset(), 0.0, 0
        while True:
            result = pipe.cycle(reading_from(td, now, pipe.road_flows, pipe.ids))
            overridden += sum(d.reason is not None for d in result.decisions)
            td = env.step(td.set(keys.ACTION, torch.tensor([d.phase for d in result.decisions])))["next"]
            now += env.decision_interval
            if bool(td.get(keys.DONE).all()):
                break
        metrics = env.episode_metrics()
    finally:
        env.close()
    assert overridden == 0 and metrics["att"] == reference["att"]


def _reading(pipe, now, **change):
    return {**reading_from(pipe._template, now, pipe.road_flows), **change}


def _run(service, script):
    async def main():
        async with TestClient(TestServer(service.app())) as client:
            return await script(client)

    return asyncio.run(main())


def test_cycles_are_answered_and_bad_input_is_refused_while_the_service_stays_up(pipeline_factory):
    pipe = pipeline_factory()
    service = RecoveryService(pipe, deadline_ms=5000)

    async def script(client):
        out = {}
        r = await client.post("/cycle", json=_reading(pipe, 0.0))
        out["first"] = (r.status, await r.json())
        r = await client.post("/cycle", data=b'{"time": 15, "observation": [[')
        out["truncated"] = (r.status, await r.json())
        r = await client.post("/cycle", json=_reading(pipe, 15.0, observation=[[0.0] * 2] * 12))
        out["shape"] = (r.status, await r.json())
        r = await client.post("/cycle", json=_reading(pipe, 15.0, extra=1))
        out["unknown"] = (r.status, await r.json())
        r = await client.post("/cycle", json=_reading(pipe, 15.0, ids=["x"] * 4))
        out["ids"] = (r.status, await r.json())
        r = await client.post("/cycle", json=_reading(pipe, 0.0))
        out["duplicate"] = (r.status, await r.json())
        bad = _reading(pipe, 15.0)
        bad["observation"][0][0] = [None, -5.0]  # a dead channel (null) and a negative count: the sanity check's
        bad["observation"][1][3] = [1e9, 2.0]  # and an absurd one
        r = await client.post("/cycle", data=json.dumps(bad).replace("null", "NaN"))
        out["nan"] = (r.status, await r.json())
        r = await client.post("/cycle", json=_reading(pipe, 30.0, roads={"on": [1]}))
        out["roads"] = (r.status, await r.json())
        r = await client.post("/cycle", data=b"x" * (2 * service.max_body))
        out["large"] = (r.status, await r.json())
        r = await client.post("/cycle", json=_reading(pipe, 30.0))
        out["after"] = (r.status, await r.json())
        out["health"] = (await client.get("/health")).status
        out["ready"] = await (await client.get("/ready")).json()
        out["metrics"] = await (await client.get("/metrics")).text()
        return out

    out = _run(service, script)
    status, body = out["first"]
    assert status == 200 and body["fallback"] is None and len(body["phases"]) == 4
    assert all(p in row for p, row in zip(body["phases"], pipe.plan.phases, strict=True)) and body["ms"] > 0
    assert out["truncated"][0] == 400 and out["truncated"][1]["reason"] == "malformed"
    assert out["shape"][0] == 400 and "observation must have shape (4, 12, 2)" in out["shape"][1]["error"]
    assert out["unknown"][0] == 400 and "unknown fields ['extra']" in out["unknown"][1]["error"]
    assert out["ids"][0] == 400 and "ids must be the signals" in out["ids"][1]["error"]
    assert out["duplicate"][0] == 409 and out["duplicate"][1]["reason"] == "out_of_order"
    assert out["nan"][0] == 200 and out["nan"][1]["fallback"] is None  # answered: the defense flagged and inpainted them
    assert out["roads"][0] == 400 and "roads must hold" in out["roads"][1]["error"]
    assert out["large"][0] == 413 and out["large"][1]["reason"] == "too_large"
    assert out["after"][0] == 200 and out["after"][1]["time"] == 30.0
    assert out["health"] == 200 and out["ready"]["ready"] and out["ready"]["defense"] == "mdrc"
    metrics = out["metrics"]
    assert "mdrc_cycles_total 3.0" in metrics and "mdrc_recovered_total 3.0" in metrics
    for reason, n in (("malformed", 1), ("invalid", 4), ("out_of_order", 1), ("too_large", 1)):
        assert f'mdrc_rejected_total{{reason="{reason}"}} {n:.1f}' in metrics
    from mdrc_rl.transforms.defense_factory import sanity_check_of

    flags = sanity_check_of(pipe.defense).flag_counts  # the NaN, negative and absurd readings: flagged, not trusted
    assert flags["nan"] == 1 and flags["absurd"] == 1, flags  # the default checks: non-finite and absurd (not negative)
    assert sanity_check_of(pipe.defense).bounds is not None  # the capacity bounds, from the layout's lanes


def test_a_slow_or_failing_recovery_is_answered_by_the_fallback_within_the_deadline(pipeline_factory):
    pipe = pipeline_factory()
    service = RecoveryService(pipe, deadline_ms=100)
    real = pipe.recommend

    def slow(checked):
        time.sleep(0.6)
        return real(checked)

    async def script(client):
        out = []
        r = await client.post("/cycle", json=_reading(pipe, 0.0))
        out.append(await r.json())
        pipe.recommend = slow
        started = time.perf_counter()
        r = await client.post("/cycle", json=_reading(pipe, 15.0))
        out.append((await r.json(), time.perf_counter() - started))
        pipe.recommend = real
        r = await client.post("/cycle", json=_reading(pipe, 30.0))  # the slow one still runs: not queued behind it
        out.append(await r.json())
        await asyncio.sleep(0.8)

        def crash(checked):
            raise RuntimeError("model crashed on purpose")

        pipe.recommend = crash
        r = await client.post("/cycle", json=_reading(pipe, 45.0))
        out.append(await r.json())
        pipe.recommend = real
        r = await client.post("/cycle", json=_reading(pipe, 60.0))
        out.append(await r.json())
        out.append(await (await client.get("/metrics")).text())
        return out

    first, (late, seconds), busy, crashed, recovered, metrics = _run(service, script)
    assert first["fallback"] is None
    assert late["fallback"] == "deadline" and seconds < 0.5 and late["recommended"] is None
    assert late["phases"] == first["phases"] and not any(late["changed"])  # held (the plan has no max green here)
    assert busy["fallback"] == "busy"
    assert crashed["fallback"] == "error" and "model crashed on purpose" in crashed["error"]
    assert recovered["fallback"] is None
    for cause in ("deadline", "busy", "error"):
        assert f'mdrc_fallbacks_total{{cause="{cause}"}} 1.0' in metrics


def test_a_token_is_required_when_given_and_off_loopback(pipeline_factory):
    with pytest.raises(ValueError, match="give token=<secret>"):
        check_binding("0.0.0.0", None)
    check_binding("0.0.0.0", "s3cret")
    check_binding("127.0.0.1", None)
    pipe = pipeline_factory()
    service = RecoveryService(pipe, token="s3cret")

    async def script(client):
        a = await client.post("/cycle", json=_reading(pipe, 0.0))
        b = await client.post("/cycle", json=_reading(pipe, 0.0), headers={"Authorization": "Bearer wrong"})
        c = await client.post("/cycle", json=_reading(pipe, 0.0), headers={"Authorization": "Bearer s3cret"})
        return a.status, b.status, c.status, (await c.json())["fallback"]

    assert _run(service, script) == (401, 401, 200, None)


def test_mdrc_serve_refuses_an_open_address_without_a_token_before_loading(capsys):
    from mdrc_rl.cli import main

    assert main(["serve", "host=0.0.0.0"]) == 2
    assert "give token=<secret>" in capsys.readouterr().err


def test_the_field_over_http_runs_the_closed_loop_run_episode_runs_and_survives_a_dead_server(pipeline_factory):
    """SUMO as the field device, the service over loopback HTTP: the ATT of the in-process episode (readings as
    JSON, float32 values round-trip exactly); with nothing listening every cycle is unavailable, the field keeps
    its phases and the episode completes."""
    from mdrc_rl.runs.episode import run_episode
    from mdrc_rl.serving.field import run_field

    reference = run_episode("grid2x2", "advanced_max_pressure", 0, defense="mdrc", progress=False, episode_seconds=300)
    pipe = pipeline_factory()
    service = RecoveryService(pipe, deadline_ms=5000)

    async def script(client):
        url = str(client.make_url("")).rstrip("/")

        first = await run_field(url, "grid2x2", seed=0, episode_seconds=300, timeout_ms=10_000)
        again = await run_field(url, "grid2x2", seed=0, episode_seconds=300, timeout_ms=10_000)  # a new run: /reset
        return first, again

    summary, again = _run(service, script)
    assert summary["cycles"] == 20 and summary["availability"] == 1.0 and summary["recovered"] == 20
    assert summary["att"] == reference["att"] and summary["latency_ms"]["p99"] > 0
    assert again["att"] == reference["att"] and again["recovered"] == 20

    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dead = asyncio.run(run_field(f"http://127.0.0.1:{port}", "grid2x2", seed=0, episode_seconds=120, timeout_ms=200))
    assert dead["cycles"] == 8 and dead["availability"] == 0.0 and dead["unavailable"] == 8
    assert all(e["phases"] == [0, 0, 0, 0] for e in dead["log"]) and dead["att"] > 0


def test_fault_injection_exists_only_when_asked_and_a_new_run_starts_from_the_phases_shown(pipeline_factory):
    pipe = pipeline_factory()
    plain, faulty = RecoveryService(pipe), RecoveryService(pipe, deadline_ms=100, faults=True)

    async def without(client):
        return (await client.post("/fault", json={"crash": 1})).status

    async def script(client):
        shown = [row[-1] for row in pipe.plan.phases]
        await client.post("/reset")
        r = await client.post("/cycle", json={**_reading(pipe, 0.0), "phases": shown})
        first = await r.json()
        assert (await client.post("/fault", json={"crash": 1})).status == 200
        crashed = await (await client.post("/cycle", json=_reading(pipe, 15.0))).json()
        bad = await client.post("/fault", data=b"{")
        return shown, first, crashed, bad.status

    assert _run(plain, without) == 404
    shown, first, crashed, bad = _run(faulty, script)
    assert first["fallback"] is None and pipe.guard is not None
    assert crashed["fallback"] == "error" and "injected model crash" in crashed["error"] and bad == 400
    # the guard started from the phases the field showed (the plan's last, not its first): where it did not change
    # phase it holds the one shown
    assert all(p == s for c, p, s in zip(first["changed"], first["phases"], shown, strict=True) if not c)
    assert any(s != row[0] for s, row in zip(shown, pipe.plan.phases, strict=True))


def test_a_reset_while_a_failing_recovery_is_in_flight_starts_the_new_run(pipeline_factory):
    """A slow recovery that then crashes, still running past its cycle's deadline when the field resets (the soak's
    slow-and-crash episode ending): the reset waits for it and starts the new run; its crash is not the reset's."""
    pipe = pipeline_factory()
    service = RecoveryService(pipe, deadline_ms=50, faults=True)

    async def script(client):
        await client.post("/reset")
        await client.post("/fault", json={"slow_ms": 300, "crash": 1})
        late = await (await client.post("/cycle", json=_reading(pipe, 0.0))).json()  # answered at the deadline
        await client.post("/fault", json={"slow_ms": 0})
        reset = await client.post("/reset", json={"seed": 3})  # the crashing recovery is still in flight
        after = await (await client.post("/cycle", json=_reading(pipe, 0.0))).json()
        return late, reset.status, await reset.json(), after

    late, status, reset, after = _run(service, script)
    assert late["fallback"] == "deadline"
    assert status == 200 and reset == {"reset": True, "seed": 3}
    assert after["fallback"] is None


def test_a_seeded_run_under_failed_sensors_recovers_what_the_in_process_episode_recovers(pipeline_factory):
    """The west and east sensors failed on the field side (a perfect detector's flags travel as ``sensor_ok``):
    RePaint draws noise, so the run is the in-process episode's only when the service seeds the defense as
    ``run_episode`` does, which ``POST /reset {"seed": s}`` (sent by the field) does; two runs agree too."""
    from mdrc_rl.runs.episode import run_episode
    from mdrc_rl.serving.field import run_field

    reference = run_episode("grid2x2", "advanced_max_pressure", 1, attack="mask_50", defense="mdrc", progress=False,
                            episode_seconds=300)  # fmt: skip
    pipe = pipeline_factory()
    service = RecoveryService(pipe, deadline_ms=5000)

    async def script(client):
        url = str(client.make_url("")).rstrip("/")
        runs = [await run_field(url, "grid2x2", seed=1, attack="mask_50", episode_seconds=300, timeout_ms=10_000) for _ in range(2)]
        bad = await client.post("/reset", json={"seed": -1})
        return runs, bad.status

    (a, b), bad = _run(service, script)
    assert a["att"] == b["att"] == reference["att"] and a["recovered"] == 20 and bad == 400


def test_a_real_log_replayed_open_loop_is_answered_every_step_within_the_plan():
    """UDOT 7115's first 10 minutes through the service of one intersection (grid1x1, the default defense without the
    road loops a log lacks): every step answered, the answers inside the plan, compared with the log's own phases."""
    from mdrc_rl.serving.log_field import log_steps, replay_log

    pipe = RecoveryPipeline("grid1x1", "advanced_max_pressure", "mdrc:conservation=0,silent_window=0,floor=0")
    service = RecoveryService(pipe, deadline_ms=5000)
    steps = log_steps("udot_7115", 0.0, 600)

    async def script(client):
        return await replay_log(str(client.make_url("")).rstrip("/"), steps, timeout_ms=10_000)

    summary = _run(service, script)
    assert summary["cycles"] == 40 and summary["availability"] == 1.0 and summary["recovered"] == 40
    assert 0.0 <= summary["agreement"] <= 1.0
    allowed = {int(p) for p in pipe.plan.phases[0]}
    assert all(e["phases"][0] in allowed for e in summary["log"])
    # 6387's right-turn channels are measured by no detector: they travel as failed sensors
    from mdrc_rl.serving.log_field import reading_of

    six = log_steps("udot_6387", 0.0, 60)
    assert reading_of(six, 0, 2)["sensor_ok"] == [six["valid"]] and not all(six["valid"])


def test_mdrc_field_replays_a_vendored_log_and_refuses_an_unknown_one(capsys, tmp_path):
    import socket

    from mdrc_rl.cli import main

    assert main(["field", "log=udot_9999", "progress=false"]) == 2
    assert "log must be one of the vendored logs" in capsys.readouterr().err
    with socket.socket() as s:  # nothing listens: every step unavailable, the replay still runs to its end
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "replay.json"
    assert main(["field", "log=udot_7115", "log_seconds=45", f"url=http://127.0.0.1:{port}", "timeout_ms=200",
                 "progress=false", f"out={out}"]) == 0  # fmt: skip
    summary = json.loads(out.read_text())
    assert summary["cycles"] == 3 and summary["unavailable"] == 3 and summary["agreement"] is None
