"""A short soak in the suite: ``benchmarks/soak_service.py``'s server and faults on a real log replayed as the field.

Three hours of UDOT 6387 (720 cycles, fast: the served city is one intersection) through ``mdrc serve`` in its own
process: NaN bursts, absurd readings and garbled or truncated messages, a slow then crashing model, and the server
killed and started again in the middle of a run (the garbage episode's, so that the crash is answered by the
server that was told to crash). No wall-clock time is asserted.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("aiohttp")

SOAK = Path(__file__).resolve().parents[1] / "benchmarks" / "soak_service.py"
pytestmark = pytest.mark.sumo


def _soak():
    spec = importlib.util.spec_from_file_location("soak_service", SOAK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_short_soak_answers_through_every_fault_and_a_restart_within_the_plan(tmp_path):
    soak = _soak()
    server = soak.Server(soak._free_port(), tmp_path / "server.log", None, soak.LOG_SCENARIO, soak.LOG_DEFENSE)
    server.start()
    try:
        # paced at 50 cycles a second: a stalled recovery then spans some 20 cycles, not the rest of the episode
        # (unpaced, a log's cycles follow each other within milliseconds and a 400 ms stall answers ~200 of them busy)
        rows = {e: soak.run_log_episode_over_http(server, "udot_6387", e, restart_at=200 if e == 7 else None, rate_hz=50.0)
                for e in (6, 7, 8)}  # fmt: skip
    finally:
        server.kill()
    assert [rows[e]["fault"] for e in (6, 7, 8)] == ["nan_bursts", "absurd_and_garbage", "slow_and_crash"]
    assert all(r["cycles"] == 240 and r["out_of_plan"] == 0 for r in rows.values())
    # each fault answered, not dropped: the NaN and absurd readings recovered or held; garbage refused, then the reading answered
    assert rows[6]["answered"] == 240 and rows[7]["refused"].get("malformed", 0) >= 8
    # killed at cycle 200: the cycles meanwhile are unanswered, the field reconnects to the restarted server
    assert rows[7]["restart_s"] is not None and 1 <= rows[7]["unavailable"] < 40
    assert rows[7]["answered"] + rows[7]["unavailable"] == 240
    # the slow model is answered by the deadline fallback (then busy while it runs), the crashing one by the error fallback
    assert rows[8]["fallbacks"].get("deadline", 0) >= 1 and rows[8]["fallbacks"].get("error", 0) >= 1
    assert rows[8]["answered"] == 240
    text, data = soak.report([rows[e] for e in (6, 7, 8)], {}, "python benchmarks/soak_service.py --log-field udot_6387", 60.0,
                             log_field="udot_6387")  # fmt: skip
    assert data["cycles"] == 720 and data["out_of_plan"] == 0 and "a real log as the field (udot_6387)" in text
    assert "| nan_bursts | 1 | – (no phases in the log) |" in text


def test_a_soak_resumes_only_a_log_of_the_defense_it_serves(tmp_path):
    soak = _soak()
    label = soak.served_label()
    assert label.startswith("mdrc_jinan_2_T150_estimate_trust4_conserve2")  # today's default, its loops included
    assert "conserve" not in soak.served_label(log_field=True)  # a log has no entry loops
    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps({"episode": 0, "defense": label}) + "\n\n" + json.dumps({"episode": 1, "defense": label}) + "\n")
    assert sorted(soak.read_log(log, label)) == [0, 1]
    assert soak.read_log(tmp_path / "none.jsonl", label) == {}
    log.write_text(json.dumps({"episode": 0}) + "\n")  # a log of before the label: which defense wrote it is unknown
    with pytest.raises(ValueError, match="was written serving 'an unlabelled defense'"):
        soak.read_log(log, label)
    whole = json.dumps({"episode": 0, "defense": label})
    log.write_text(whole + '\n{"episode": 1, "def')  # killed while writing episode 1: it is dropped, the rest kept
    assert sorted(soak.read_log(log, label)) == [0] and log.read_text() == whole + "\n"
    log.write_text('{"episode": 0, "def\n' + whole + "\n")  # a broken line before others is no kill: refused
    with pytest.raises(ValueError, match="is not a JSON line"):
        soak.read_log(log, label)
