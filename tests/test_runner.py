"""The grid runner (``mdrc_rl.runs.runner``) and its claims (``mdrc_rl.runs.claims``).

Scheduling skips stored cells; a claimed cell whose driver died is taken again; two drivers on one store never
run a cell twice; failures are retried then reported without stopping the grid; a worker that dies is
replaced; a driver killed with ``kill -9`` resumes to the records of an uninterrupted run; the Ray backend end
to end on a local instance. The tasks are ``mdrc_rl.runs.example_tasks`` (no SUMO) but for the episode cells.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from mdrc_rl.runs.claims import ClaimBook
from mdrc_rl.runs.runner import Cell, run_cells
from mdrc_rl.runs.store import ResultStore

TASKS = "mdrc_rl.runs.example_tasks"


def cells(n: int, task: str = "square", **config) -> list[Cell]:
    return [Cell("example", {"x": x, **config}, f"x{x}", task=f"{TASKS}:{task}") for x in range(n)]


def test_stored_cells_are_not_scheduled_and_a_cell_given_twice_runs_once(tmp_path):
    store = ResultStore(tmp_path)
    grid = cells(3)
    store.put("example", grid[0].config, {"y": -1}, "x0")
    report = run_cells(store, [*grid, grid[1]], backend="inline", progress=False)
    assert (report.skipped, report.ran, report.failed) == (1, 2, [])
    assert [store.get("example", c.config)["y"] for c in grid] == [-1, 1, 4]  # the stored one was not run again
    assert not list((tmp_path / ".claims" / "example").glob("*.json"))  # every claim released


def test_local_runs_cells_in_worker_processes_kept_or_fresh(tmp_path):
    store = ResultStore(tmp_path)
    report = run_cells(store, cells(4, sleep=0.2), backend="local", workers=2, progress=False)
    assert report.ran == 4 and not report.failed and set(report.seconds) == {"x0", "x1", "x2", "x3"}
    pids = [store.get("example", c.config)["pid"] for c in cells(4, sleep=0.2)]
    assert len(set(pids)) <= 2 and os.getpid() not in pids  # two workers, kept for the grid
    fresh = ResultStore(tmp_path / "fresh")
    run_cells(fresh, cells(4), backend="local", workers=2, cells_per_worker=1, progress=False)
    assert len({fresh.get("example", c.config)["pid"] for c in cells(4)}) == 4  # a fresh process per cell
    machine = store.record("example", cells(1, sleep=0.2)[0].config)["machine"]  # the worker's, stored with its record
    assert machine["cpus"] == os.cpu_count() and machine["python"] and set(machine) >= {"cpu", "torch", "sumo"}


def test_a_failing_cell_is_retried_then_reported_and_the_grid_goes_on(tmp_path):
    store = ResultStore(tmp_path)
    once = [Cell("example", {"x": 5, "fail": 1, "attempts": str(tmp_path / "a5")}, "x5", task=f"{TASKS}:flaky")]
    always = [Cell("example", {"x": 6, "fail": 99, "attempts": str(tmp_path / "a6")}, "x6", task=f"{TASKS}:flaky")]
    report = run_cells(store, [*once, *always, *cells(2)], backend="local", workers=2, retries=2, progress=False)
    assert report.ran == 3 and store.get("example", once[0].config)["y"] == 25
    assert len(report.failed) == 1
    failed = report.failed[0]
    assert failed["label"] == "x6" and failed["attempts"] == 3 and failed["config"]["x"] == 6
    assert "RuntimeError: failure on purpose for x=6" in failed["error"] and "x6 after 3 attempts" in report.summary()
    assert (tmp_path / "a6").read_text() == "3" and store.get("example", always[0].config) is None


def test_a_worker_that_dies_is_replaced_and_its_cell_run_again(tmp_path):
    store = ResultStore(tmp_path)
    dying = Cell("example", {"x": 7, "fail": 1, "attempts": str(tmp_path / "a7")}, "x7", task=f"{TASKS}:dies")
    report = run_cells(store, [dying, *cells(2)], backend="local", workers=1, retries=1, progress=False)
    assert not report.failed and store.get("example", dying.config)["y"] == 49
    assert (tmp_path / "a7").read_text() == "2"


def test_a_cell_beyond_its_memory_bound_fails_alone_and_the_others_run(tmp_path):
    store = ResultStore(tmp_path)
    small = Cell("example", {"x": 2, "mb": 8}, "small", task=f"{TASKS}:allocate")
    large = Cell("example", {"x": 3, "mb": 1024}, "large", task=f"{TASKS}:allocate")
    report = run_cells(store, [large, small], backend="local", workers=1, retries=0, memory_mb=512, progress=False)
    assert store.get("example", small.config)["y"] == 4 and store.get("example", large.config) is None
    assert [f["label"] for f in report.failed] == ["large"] and "MemoryError" in report.failed[0]["error"]
    again = run_cells(store, [large], backend="local", workers=1, memory_mb=0, progress=False)  # 0: no bound
    assert again.ran == 1 and store.get("example", large.config)["y"] == 9
    with pytest.raises(ValueError, match="memory_mb must be a whole number"):
        run_cells(store, [small], backend="local", memory_mb=-1, progress=False)


def test_a_live_claim_holds_a_dead_or_expired_one_does_not(tmp_path):
    store = ResultStore(tmp_path)
    other = ClaimBook(store, lease_s=60)
    cfg = {"x": 1}
    assert other.claim("example", cfg)
    mine = ClaimBook(store, lease_s=60)
    assert not mine.claim("example", cfg)  # live: this process holds it under another token
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    path = other.path("example", cfg)
    path.write_text(json.dumps({**json.loads(path.read_text()), "pid": int(dead.stdout)}))
    assert mine.claim("example", cfg)  # its holder's process is gone: taken at once
    assert not other.renew("example", cfg)  # and the old holder knows it lost it
    path.write_text(json.dumps({"token": "x", "host": "elsewhere", "pid": 1, "expires": time.time() - 1}))
    assert other.claim("example", cfg)  # expired
    path.write_text("{not json")
    assert mine.claim("example", cfg)  # an unreadable claim is no claim
    with pytest.raises(ValueError, match="lease_s must be a positive number"):
        ClaimBook(store, lease_s=0)


def test_a_cell_claimed_by_another_driver_waits_for_its_record(tmp_path, monkeypatch):
    import mdrc_rl.runs.runner as runner

    monkeypatch.setattr(runner, "POLL_S", 0.05)
    store = ResultStore(tmp_path)
    grid = cells(2)
    other = ClaimBook(store, lease_s=60)
    assert other.claim("example", grid[0].config)
    polls = []

    def sleep(s):  # the other driver stores its record while this one waits
        polls.append(s)
        if len(polls) == 2:
            store.put("example", grid[0].config, {"y": 100}, "x0")
            other.release("example", grid[0].config)

    monkeypatch.setattr(runner.time, "sleep", sleep)
    report = run_cells(store, grid, backend="inline", progress=False)
    assert (report.ran, report.elsewhere) == (1, 1) and store.get("example", grid[0].config)["y"] == 100


DRIVER = textwrap.dedent("""
    import sys
    from mdrc_rl.runs.runner import Cell, run_cells
    from mdrc_rl.runs.store import ResultStore
    root, backend, n, sleep, attempts = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
    lease = float(sys.argv[6]) if len(sys.argv) > 6 else 120.0
    grid = [Cell("example", {"x": x, "fail": 0, "sleep": sleep, "attempts": f"{attempts}/a{x}"}, f"x{x}",
                 task="mdrc_rl.runs.example_tasks:flaky") for x in range(n)]
    report = run_cells(ResultStore(root), grid, backend=backend, workers=1, progress=False, lease_s=lease)
    print(report.ran, report.skipped, report.elsewhere, len(report.failed))
""")


def _driver(tmp_path, backend: str, n: int, sleep: float, lease: float = 120.0) -> subprocess.Popen:
    (tmp_path / "attempts").mkdir(exist_ok=True)
    return subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path / "store"), backend, str(n), str(sleep),
                             str(tmp_path / "attempts"), str(lease)], stdout=subprocess.PIPE, text=True)  # fmt: skip


def test_two_drivers_on_one_store_never_run_a_cell_twice(tmp_path):
    drivers = [_driver(tmp_path, "inline", 6, 0.3) for _ in range(2)]
    outs = [d.communicate(timeout=120)[0].split() for d in drivers]
    assert all(d.returncode == 0 for d in drivers)
    ran = sum(int(o[0]) for o in outs)
    assert ran == 6 and all(int(o[3]) == 0 for o in outs)
    assert sorted(p.read_text() for p in (tmp_path / "attempts").glob("a*")) == ["1"] * 6  # each cell's task ran once
    store = ResultStore(tmp_path / "store")
    assert all(store.get("example", {"x": x, "fail": 0, "sleep": 0.3, "attempts": str(tmp_path / "attempts" / f"a{x}")})
               for x in range(6))  # fmt: skip


def test_an_inline_cell_longer_than_the_lease_is_not_taken_by_the_other_driver(tmp_path):
    # inline runs the cell inside the driver's loop: its claim is renewed from a thread while it runs
    drivers = [_driver(tmp_path, "inline", 3, 1.2, lease=0.6) for _ in range(2)]
    outs = [d.communicate(timeout=120)[0].split() for d in drivers]
    assert all(d.returncode == 0 for d in drivers)
    assert sum(int(o[0]) for o in outs) == 3
    assert sorted(p.read_text() for p in (tmp_path / "attempts").glob("a*")) == ["1"] * 3  # each cell's task ran once


def test_a_driver_killed_mid_grid_resumes_to_the_records_of_an_uninterrupted_run(tmp_path):
    driver = _driver(tmp_path, "local", 6, 0.5)
    episodes = tmp_path / "store" / "example"
    deadline = time.time() + 120
    while len(list(episodes.glob("*.json"))) < 2 and time.time() < deadline:
        time.sleep(0.05)
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    stored = len(list(episodes.glob("*.json")))
    assert 2 <= stored < 6
    resumed = _driver(tmp_path, "local", 6, 0.5)
    ran, skipped, _, failed = (int(x) for x in resumed.communicate(timeout=120)[0].split())
    assert resumed.returncode == 0 and failed == 0 and skipped >= stored and ran + skipped == 6
    records = {json.loads(p.read_text())["label"]: json.loads(p.read_text())["result"]["y"] for p in episodes.glob("*.json")}
    assert records == {f"x{x}": x * x for x in range(6)}
    assert not list((tmp_path / "store" / ".claims" / "example").glob("*.json"))
    assert sorted(p.name for p in episodes.iterdir() if not p.name.endswith(".json")) == []  # the records' folder holds records
    assert not list(episodes.glob(".*.tmp"))  # no half-written record


def test_inline_lets_a_cells_error_through_and_leaves_no_claim(tmp_path):
    store = ResultStore(tmp_path)
    bad = Cell("example", {"x": 1, "fail": 1, "attempts": str(tmp_path / "a")}, "x1", task=f"{TASKS}:flaky")
    with pytest.raises(RuntimeError, match="failure on purpose"):
        run_cells(store, [bad], backend="inline", progress=False)
    assert not list((tmp_path / ".claims" / "example").glob("*.json"))


def test_bad_settings_are_refused_before_anything_runs(tmp_path):
    store = ResultStore(tmp_path)
    with pytest.raises(ValueError, match="backend must be one of"):
        run_cells(store, cells(1), backend="spark")
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        run_cells(store, cells(1), backend="local", workers=0)
    with pytest.raises(ValueError, match="retries must be a whole number"):
        run_cells(store, cells(1), retries=-1)
    with pytest.raises(ValueError, match="cells_per_worker must be a positive integer"):
        run_cells(store, cells(1), cells_per_worker=0)
    assert not (tmp_path / "example").exists()


def test_the_ray_backend_end_to_end_on_a_local_instance(tmp_path):
    pytest.importorskip("ray", reason="Ray is the optional extra mdrc_rl[ray] (pip install 'mdrc_rl[ray]'), not installed here")
    from mdrc_rl.runs.grid import run_grid

    store = ResultStore(tmp_path)
    env = {"episode_seconds": 60}
    results = run_grid(store, ["grid2x2"], ["fixed_time"], [0, 1], env=env, progress=False, backend="ray", workers=2)
    assert len(results) == 2 and all(r["att"] > 0 for r in results)
    here = run_grid(ResultStore(tmp_path / "here"), ["grid2x2"], ["fixed_time"], [0, 1], env=env, progress=False)
    assert [r["att"] for r in results] == [r["att"] for r in here]  # the same episodes, wherever they ran
