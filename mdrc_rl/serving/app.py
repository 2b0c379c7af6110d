"""``mdrc serve``: the recovery pipeline behind an HTTP/JSON service, every cycle answered within its deadline.

Why HTTP/JSON on aiohttp: a field controller's acquisition box, a test script and ``curl`` all speak it without
generated stubs; aiohttp is a maintained asyncio server (and client, which ``mdrc field`` uses), so a cycle's
deadline is an ``asyncio`` timeout while the recovery runs off the event loop, and the health, readiness and
metrics endpoints answer even while a recovery is slow. gRPC would add a schema compiler for no gain at one
message per second.

Endpoints:

- ``POST /cycle``: a reading (:meth:`~mdrc_rl.serving.pipeline.RecoveryPipeline.check`) -> the validated phase per
  intersection: ``{"time", "phases", "changed", "reasons", "clearance_until", "recommended", "fallback", "ms"}``.
  ``fallback`` is null when the controller's recommendation (through the plan check) was answered, else why the
  safe fallback (the current phases, through the plan check) was: ``deadline`` (the recovery took longer than
  ``deadline_ms``), ``busy`` (a recovery is still running: the cycle is not queued behind it), ``error`` (the
  defense or the controller failed; the message is in ``error``). An unusable reading is refused with a 4xx and
  ``{"error", "reason"}`` (``malformed``, ``invalid``, ``out_of_order``, ``too_large``, ``unauthorized``); the
  service stays up and nothing of its state changes.
- ``POST /reset``: a new run (a field starting over: the signals' state and the defense's history forgotten;
  ``{"seed": s}`` seeds the defense's draws as an in-process episode of seed s).
- ``GET /health`` (the process answers), ``GET /ready`` (503 while a recovery has been running for more than ten
  deadlines), ``GET /metrics`` (Prometheus text: cycles, fallbacks by cause, rejected by reason, recovery and
  answer latency histograms).

Bound to loopback by default; any other address needs a token, sent as ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import hmac
import ipaddress
import json
import time

from aiohttp import web
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    generate_latest,
)

from mdrc_rl.serving.pipeline import RecoveryPipeline

FALLBACKS = ("deadline", "busy", "error")
REJECTED = ("malformed", "invalid", "out_of_order", "too_large", "unauthorized")
#: Latency buckets (s): a 1 Hz loop's budget is far above the top one.
BUCKETS = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (or ``localhost``).

    Examples:
        >>> is_loopback("127.0.0.1"), is_loopback("::1"), is_loopback("localhost"), is_loopback("0.0.0.0")
        (True, True, True, False)
    """
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_binding(host: str, token: str | None) -> None:
    """``ValueError`` unless the service binds to loopback or has a token."""
    if not is_loopback(host) and not token:
        raise ValueError(f"host={host} is reachable from other machines: give token=<secret> (clients send "
                         "'Authorization: Bearer <secret>'), or bind to 127.0.0.1")  # fmt: skip


class _Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.cycles = Counter("mdrc_cycles", "Cycles answered", registry=self.registry)
        self.recovered = Counter("mdrc_recovered", "Cycles answered with the controller's recommendation", registry=self.registry)
        self.fallbacks = Counter("mdrc_fallbacks", "Cycles answered with the safe fallback, by cause", ["cause"], registry=self.registry)
        self.rejected = Counter("mdrc_rejected", "Requests refused, by reason", ["reason"], registry=self.registry)
        self.overridden = Counter("mdrc_plan_overrides", "Recommendations the plan check changed, by reason", ["reason"],
                                  registry=self.registry)  # fmt: skip
        self.recovery_seconds = Histogram("mdrc_recovery_seconds", "Defense and controller time per cycle", buckets=BUCKETS,
                                          registry=self.registry)  # fmt: skip
        self.answer_seconds = Histogram("mdrc_answer_seconds", "Time from request to answer", buckets=BUCKETS, registry=self.registry)
        for cause in FALLBACKS:
            self.fallbacks.labels(cause)
        for reason in REJECTED:
            self.rejected.labels(reason)


class RecoveryService:
    """The state of one service: its pipeline, the worker thread recoveries run on, the metrics.

    Args:
        pipeline: The city's :class:`~mdrc_rl.serving.pipeline.RecoveryPipeline`.
        deadline_ms: Longest a cycle may take before the fallback answers it.
        token: Required of every ``POST /cycle`` when given.
        max_body_kb: Largest request body (KiB); a larger one is refused (413).
    """

    def __init__(self, pipeline: RecoveryPipeline, deadline_ms: float = 200.0, token: str | None = None,
                 max_body_kb: int = 1024, faults: bool = False) -> None:  # fmt: skip
        if not deadline_ms > 0:
            raise ValueError(f"deadline_ms must be > 0, got {deadline_ms!r}")
        self.faults = bool(faults)
        self._fault = {"slow_ms": 0.0, "crash": 0}
        self.pipeline, self.deadline_s, self.token, self.max_body = pipeline, float(deadline_ms) / 1e3, token, int(max_body_kb) * 1024
        self.metrics = _Metrics()
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="mdrc-recovery")
        self._running: concurrent.futures.Future | None = None
        self._running_since = 0.0
        self._lock = asyncio.Lock()
        self._shown = None

    def app(self) -> web.Application:
        app = web.Application(client_max_size=self.max_body, middlewares=[self._too_large])
        app.router.add_post("/cycle", self.cycle)
        app.router.add_post("/reset", self.reset)
        if self.faults:
            app.router.add_post("/fault", self.fault)
        app.router.add_get("/health", self.health)
        app.router.add_get("/ready", self.ready)
        app.router.add_get("/metrics", self.prometheus)
        app.on_cleanup.append(self._close)
        return app

    async def _close(self, app) -> None:
        self._worker.shutdown(wait=False, cancel_futures=True)

    @web.middleware
    async def _too_large(self, request, handler):
        try:
            return await handler(request)
        except web.HTTPRequestEntityTooLarge:
            return self._refuse("too_large", f"the request is larger than {self.max_body // 1024} KiB", 413)

    def _refuse(self, reason: str, message: str, status: int) -> web.Response:
        self.metrics.rejected.labels(reason).inc()
        return web.json_response({"error": message, "reason": reason}, status=status)

    def _unauthorized(self, request: web.Request) -> web.Response | None:
        if self.token is None:
            return None
        given = request.headers.get("Authorization", "")
        if hmac.compare_digest(given.encode(), f"Bearer {self.token}".encode()):
            return None
        return self._refuse("unauthorized", "missing or wrong token (Authorization: Bearer <token>)", 401)

    async def reset(self, request: web.Request) -> web.Response:
        """A new run: the signals' state and the defense's history forgotten (a field device starting over); a body
        ``{"seed": s}`` also seeds the defense's draws for the run."""
        if (refused := self._unauthorized(request)) is not None:
            return refused
        raw = await request.read()
        try:
            seed = json.loads(raw).get("seed") if raw.strip() else None
        except (ValueError, AttributeError) as err:
            return self._refuse("malformed", f"a reset's body is {{'seed': s}} or empty: {err}", 400)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**31):
            return self._refuse("invalid", f"seed must be an integer in [0, 2**31), got {seed!r}", 400)
        async with self._lock:
            if self._running is not None and not self._running.done():
                # the recovery in flight finishes on the old run's state; its failure is the old run's (answered to
                # its cycle as the error fallback, or past that cycle's deadline), never the new run's refusal
                with contextlib.suppress(Exception):
                    await asyncio.wrap_future(self._running)
            self.pipeline.restart(seed)
        return web.json_response({"reset": True, "seed": seed})

    async def fault(self, request: web.Request) -> web.Response:
        """Fault injection for soak tests (only when the service was started with ``faults``): ``{"slow_ms": x}``
        makes every recovery sleep x ms first, ``{"crash": n}`` makes the next n recoveries raise."""
        if (refused := self._unauthorized(request)) is not None:
            return refused
        try:
            body = json.loads(await request.read())
            self._fault["slow_ms"] = float(body.get("slow_ms", self._fault["slow_ms"]))
            self._fault["crash"] = int(body.get("crash", self._fault["crash"]))
        except (ValueError, TypeError, AttributeError) as err:
            return self._refuse("malformed", f"a fault is {{'slow_ms': ms, 'crash': n}}: {err}", 400)
        return web.json_response(self._fault)

    def _recommend(self, checked: dict):
        """The pipeline's recommendation, with the injected faults (soak tests) in front."""
        if self._fault["slow_ms"] > 0:
            time.sleep(self._fault["slow_ms"] / 1e3)
        if self._fault["crash"] > 0:
            self._fault["crash"] -= 1
            raise RuntimeError("injected model crash (soak test fault)")
        return self.pipeline.recommend(checked)

    async def cycle(self, request: web.Request) -> web.Response:
        received = time.perf_counter()
        if (refused := self._unauthorized(request)) is not None:
            return refused
        try:
            reading = json.loads(await request.read())
        except web.HTTPRequestEntityTooLarge:
            raise
        except (ValueError, UnicodeDecodeError) as err:
            return self._refuse("malformed", f"the body is not JSON: {err}", 400)
        if self._lock.locked():  # another cycle is being answered: shed this one, queue nothing
            return web.json_response(self._shed(reading))
        async with self._lock:  # one cycle's check and decision at a time: the plan state is the event loop's
            try:
                checked = self.pipeline.check(reading)
            except ValueError as err:
                reason = "out_of_order" if "readings must come in order" in str(err) else "invalid"
                return self._refuse(reason, str(err), 409 if reason == "out_of_order" else 400)
            body = await self._answer(checked)
        self.metrics.cycles.inc()
        self.metrics.answer_seconds.observe(time.perf_counter() - received)
        return web.json_response(body)

    async def _answer(self, checked: dict) -> dict:
        now = checked["time"]
        self._shown = checked.get("phases")
        if self._running is not None and not self._running.done():
            return self._fallback(now, "busy")
        loop = asyncio.get_running_loop()
        recommend = self._recommend if self.faults else self.pipeline.recommend
        self._running, self._running_since = self._worker.submit(recommend, checked), time.monotonic()
        try:
            recommended, out, ms = await asyncio.wait_for(asyncio.wrap_future(self._running, loop=loop), self.deadline_s)
        except TimeoutError:
            return self._fallback(now, "deadline")
        except Exception as err:  # noqa: BLE001 - any failure of the defense or the controller: the fallback answers
            return self._fallback(now, "error", f"{type(err).__name__}: {err}")
        result = self.pipeline.decide(checked, recommended, out, ms)
        self.metrics.recovered.inc()
        self.metrics.recovery_seconds.observe(ms / 1e3)
        for d in result.decisions:
            if d.reason is not None:
                self.metrics.overridden.labels(d.reason).inc()
        return _body(now, result.decisions, result.recommended, None, ms)

    def _fallback(self, now: float, cause: str, error: str | None = None) -> dict:
        self.metrics.fallbacks.labels(cause).inc()
        body = _body(now, self.pipeline.hold(now, self._shown), None, cause, None)
        if error is not None:
            body["error"] = error
        return body

    def _shed(self, reading) -> dict:
        """The answer to a cycle that came while another was being answered: the phases shown now, nothing changed
        (no state is touched: the cycle in progress owns it); the next cycle answered applies the plan's limits."""
        self.metrics.fallbacks.labels("busy").inc()
        self.metrics.cycles.inc()
        guard = self.pipeline.guard
        phases = guard.current() if guard is not None else [row[0] for row in self.pipeline.plan.phases]
        now = reading.get("time") if isinstance(reading, dict) else None
        return {"time": now, "phases": phases, "changed": [False] * len(phases), "reasons": ["busy"] * len(phases),
                "clearance_until": [None] * len(phases), "recommended": None, "fallback": "busy", "ms": None}  # fmt: skip

    async def health(self, request: web.Request) -> web.Response:
        return web.json_response({"status": "ok"})

    async def ready(self, request: web.Request) -> web.Response:
        stuck = self._running is not None and not self._running.done() and time.monotonic() - self._running_since > 10 * self.deadline_s
        body = {"ready": not stuck, "signals": list(self.pipeline.ids), "defense": self.pipeline.defense_cfg.get("name"),
                "controller": self.pipeline.controller_cfg["name"]}  # fmt: skip
        return web.json_response(body, status=503 if stuck else 200)

    async def prometheus(self, request: web.Request) -> web.Response:
        return web.Response(body=generate_latest(self.metrics.registry), headers={"Content-Type": CONTENT_TYPE_LATEST})


def _body(now: float, decisions, recommended, fallback: str | None, ms: float | None) -> dict:
    return {"time": now, "phases": [d.phase for d in decisions], "changed": [d.changed for d in decisions],
            "reasons": [d.reason for d in decisions], "clearance_until": [d.clearance_until for d in decisions],
            "recommended": recommended, "fallback": fallback, "ms": ms}  # fmt: skip


def serve(pipeline: RecoveryPipeline, host: str = "127.0.0.1", port: int = 8765, token: str | None = None,
          deadline_ms: float = 200.0, max_body_kb: int = 1024, faults: bool = False) -> None:  # fmt: skip
    """Run the service until interrupted (``ValueError``: a non-loopback address without a token)."""
    check_binding(host, token)
    service = RecoveryService(pipeline, deadline_ms, token, max_body_kb, faults)
    web.run_app(service.app(), host=host, port=int(port), print=lambda text: print(text, flush=True))
