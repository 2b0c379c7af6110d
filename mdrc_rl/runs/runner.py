"""One grid runner for every study: each cell a task on a backend, the store the only coordination.

A *cell* is one record to make (:class:`Cell`: its kind, its fully resolved config, a label, the code
version and the task that computes it, a ``"module:function"`` called with the config). :func:`run_cells`
runs the cells a store lacks on a backend:

- ``inline``: one after another in this process (what the studies did before; tests, debugging): a
  cell's exception propagates with its traceback, no retries;
- ``local``: ``workers`` worker processes on this machine (a ``spawn`` pool: libsumo holds one simulation
  per process, so each process runs one cell at a time, one after another as the inline backend does);
- ``ray``: one Ray task per cell (one CPU each), on the instance ``ray.init`` finds (``RAY_ADDRESS`` or
  ``address=``: a cluster) or a local one started with ``workers`` CPUs.

``cells_per_worker`` bounds how many cells a worker process runs before it is replaced (1: a fresh
process per cell, which pays the imports and the scenario's first load every cell; None: kept for the
grid).

**Coordination is the store's.** A cell already stored is not scheduled. A cell is claimed
(:class:`~mdrc_rl.runs.claims.ClaimBook`) before it is submitted and its claim renewed while it runs, so
two drivers on one store never run a cell at once; a claim whose driver died (killed, or its lease
expired) is taken again. **Results travel back to the driver** (the pool's pipe, Ray's object store),
which writes each record atomically as it arrives and then releases the claim: workers need no access
to the store's file system, which is what a Ray cluster without a shared disk has, and every record has
one writer. Each record holds the worker's ``machine`` (:func:`machine_info`: CPU, Python, torch and its
threads, SUMO): what its numbers depend on beyond the config.

A cell that fails (an exception, or its worker process dying) is run again up to ``retries`` times, then
reported by its label, config and error (:class:`GridReport`) without stopping the grid. One progress
bar shows the cells done, running, failed and waiting on another driver, with the time left.

Examples:
    >>> import tempfile
    >>> from mdrc_rl.runs.store import ResultStore
    >>> store = ResultStore(tempfile.mkdtemp())
    >>> cells = [Cell("example", {"x": x}, f"x{x}", task="mdrc_rl.runs.example_tasks:square") for x in (2, 3)]
    >>> report = run_cells(store, cells, backend="inline", progress=False)
    >>> [store.get("example", c.config)["y"] for c in cells], report.ran, report.failed
    ([4, 9], 2, [])
    >>> run_cells(store, cells, backend="inline", progress=False).skipped
    2
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import importlib
import os
import platform
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from tqdm.auto import tqdm

from mdrc_rl.io import replace_atomic
from mdrc_rl.runs.claims import DEFAULT_LEASE_S, ClaimBook
from mdrc_rl.runs.store import BASE_CODE_VERSION, ResultStore, config_key

BACKENDS = ("inline", "local", "ray")
RAY_MISSING = "backend='ray' needs Ray, the optional extra: pip install 'mdrc_rl[ray]'"
#: How long the driver waits for a result before it renews its claims and looks at cells held elsewhere (s).
POLL_S = 2.0
#: What :func:`~mdrc_rl.runs.grid.run_grid` runs on when its caller names no backend (:func:`grid_settings`).
#: A context variable, so a block's settings hold for the code it calls (threads and asyncio tasks started elsewhere
#: keep their own).
_SETTINGS: contextvars.ContextVar[tuple[str, int | None, int | None]] = contextvars.ContextVar(
    "mdrc_grid_settings", default=("inline", None, None)
)


@contextlib.contextmanager
def grid_settings(backend: str, workers: int | None = None, memory_mb: int | None = None) -> Iterator[None]:
    """Within the block, every :func:`~mdrc_rl.runs.grid.run_grid` that names no backend runs on this one: how
    ``mdrc <report> backend=local workers=2`` reaches the grids of a study without each passing it on.

    Examples:
        >>> with grid_settings("local", 2):
        ...     current_settings()
        {'backend': 'local', 'workers': 2, 'memory_mb': None}
        >>> current_settings()["backend"]
        'inline'
    """
    _check(backend, workers, 0)
    token = _SETTINGS.set((backend, workers, memory_mb))
    try:
        yield
    finally:
        _SETTINGS.reset(token)


def current_settings() -> dict[str, Any]:
    """The backend, workers and memory bound a grid that names none runs on (keyword arguments of :func:`run_cells`)."""
    return dict(zip(("backend", "workers", "memory_mb"), _SETTINGS.get(), strict=True))


@dataclasses.dataclass(frozen=True)
class Cell:
    """One record to make.

    Args:
        kind: The store's kind (``episode``, ...).
        config: The fully resolved config: the record's key, and what the task is called with.
        label: The record's label (for people and file names).
        code_version: The code version of the kind (``runs.grid.CODE_VERSION`` for episodes).
        task: ``"module:function"``: ``function(config)`` returns the result (JSON-able); with ``inputs``,
            ``function(config, inputs)``.
        inputs: What the task reads beyond its config that is no part of the record's key (where a model's
            training data lies: the key names the data by its content). Paths in it must exist where the task
            runs (this machine, or a cluster's shared disk).
        artefact: The record is a store artefact (a trained model): the task returns ``{"artefact": bytes,
            "summary": {...}}``, and the driver writes the bytes as the artefact's file and the summary as its
            record (:meth:`~mdrc_rl.runs.store.ResultStore.put_artefact`); a cell is stored when its artefact is.
    """

    kind: str
    config: Mapping
    label: str = ""
    code_version: int = BASE_CODE_VERSION
    task: str = "mdrc_rl.runs.grid:run_config"
    inputs: Mapping | None = None
    artefact: bool = False


@dataclasses.dataclass
class GridReport:
    """What :func:`run_cells` did: cells found stored, run here, stored by another driver meanwhile, failed."""

    skipped: int = 0
    ran: int = 0
    elsewhere: int = 0
    failed: list[dict] = dataclasses.field(default_factory=list)
    """One entry per cell given up: ``label``, ``config``, ``error`` (the last), ``attempts``."""
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    """Label -> the task's own run time in its worker (s), for the cells run here."""

    def summary(self) -> str:
        """One line: the counts, and each failed cell's label and error."""
        line = f"{self.ran} run, {self.skipped} already stored, {self.elsewhere} stored by another driver, {len(self.failed)} failed"
        return line + "".join(f"\n  failed {f['label']} after {f['attempts']} attempts: {f['error']}" for f in self.failed)


def call_task(task: str, config: Mapping, threads: int | None = None, memory_mb: int | None = None,
              inputs: Mapping | None = None) -> dict:  # fmt: skip
    """Run ``task`` on ``config`` (in a worker): ``{"result": ..., "seconds": ..., "pid": ...}``.

    ``threads``: torch's intra-op threads for the task (set where the task's module imported torch; a task
    that needs no torch does not pay for importing it). ``memory_mb``: the worker's bound on private memory
    (``RLIMIT_DATA``: heap and anonymous mappings, where tensors and SUMO's network live; shared libraries and
    Ray's shared object store are not counted), set before the task runs; an allocation beyond it fails in the
    task (``MemoryError``, or the worker dies), which the runner reports with the cell."""
    if memory_mb is not None:
        import resource

        _, hard = resource.getrlimit(resource.RLIMIT_DATA)
        limit = int(memory_mb) * 2**20
        resource.setrlimit(resource.RLIMIT_DATA, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard))
    if threads is not None:
        os.environ["OMP_NUM_THREADS"] = str(int(threads))  # read by torch when it is first imported
    module, _, name = task.partition(":")
    function: Callable[[Mapping], Any] = getattr(importlib.import_module(module), name)
    if threads is not None and "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(threads))
    started = time.perf_counter()
    result = function(config) if inputs is None else function(config, inputs)
    return {"result": result, "seconds": time.perf_counter() - started, "pid": os.getpid(), "machine": machine_info()}


def machine_info() -> dict:
    """What a record's numbers depend on beyond its config: the CPU, its count, Python, torch (and its threads
    in this process), SUMO. Stored with each record the runner writes (``machine``), from the worker that ran it.

    Examples:
        >>> sorted(machine_info())
        ['cpu', 'cpus', 'python', 'sumo', 'torch', 'torch_threads']
    """
    torch = sys.modules.get("torch")
    return {**_static_machine(), "torch_threads": None if torch is None else torch.get_num_threads()}


@functools.cache
def _static_machine() -> dict:
    """What does not change within a worker process: read once."""
    from importlib.metadata import PackageNotFoundError, version

    def installed(name: str) -> str | None:
        try:
            return version(name)
        except PackageNotFoundError:
            return None

    cpu = platform.machine()
    try:
        with open("/proc/cpuinfo") as handle:
            cpu = next((line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cpus": os.cpu_count(), "python": platform.python_version(), "torch": installed("torch"),
            "sumo": installed("eclipse-sumo")}


def default_memory_mb(workers: int) -> int | None:
    """The memory bound of a worker when none is given: nine tenths of this machine's memory shared by the workers
    (None where the machine's memory cannot be read). A runaway cell then fails alone, not the machine.

    Examples:
        >>> default_memory_mb(2) is None or default_memory_mb(1) >= default_memory_mb(2)
        True
    """
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None
    return max(1, int(0.9 * total / 2**20 / max(1, workers)))


def _bound(memory_mb: int | None, workers: int) -> int | None:
    """The worker's memory bound of ``run_cells``' ``memory_mb`` (None: the default, 0: none)."""
    return default_memory_mb(workers) if memory_mb is None else (memory_mb or None)


def _check(backend: str, workers: int | None, retries: int) -> int:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is None:
        workers = 1 if backend == "inline" else max(1, os.cpu_count() or 1)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries must be a whole number >= 0, got {retries!r}")
    if backend == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ValueError(RAY_MISSING)
    return workers


def run_cells(
    store: ResultStore,
    cells: Sequence[Cell],
    backend: str = "local",
    workers: int | None = None,
    retries: int = 1,
    threads: int | None = 1,
    lease_s: float = DEFAULT_LEASE_S,
    address: str | None = None,
    cells_per_worker: int | None = None,
    memory_mb: int | None = None,
    progress: bool = True,
) -> GridReport:
    """Make every record of ``cells`` the store lacks, on ``backend`` (module docstring).

    Args:
        store: Where the records are read and written.
        cells: The grid (a cell given twice runs once).
        backend: ``inline``, ``local`` or ``ray``.
        workers: Cells at once (default: this machine's CPUs; ``inline``: 1).
        retries: Runs again of a failed cell before it is given up.
        threads: torch threads per task (None: torch's default); ``inline`` leaves this process's alone.
        lease_s: How long a claim holds without renewal (s).
        address: ``ray``: the cluster's address (default: ``RAY_ADDRESS``, or a local instance).
        cells_per_worker: ``local`` and ``ray``: cells a worker process runs before it is replaced (None: no bound).
        memory_mb: ``local`` and ``ray``: each worker's bound on private memory, MiB (:func:`call_task`; None:
            :func:`default_memory_mb`, 0: no bound). ``ray`` also asks the scheduler for a bound given here
            (``memory=``: a cluster places the task where that much is free), not for the default.
            ``inline`` runs in this process and bounds nothing.
        progress: Show the progress bar.

    Returns:
        A :class:`GridReport`.

    Raises:
        ValueError: an unknown backend, a bad ``workers``/``retries``, or Ray missing.
    """
    workers = _check(backend, workers, retries)
    if cells_per_worker is not None and (isinstance(cells_per_worker, bool) or not isinstance(cells_per_worker, int)
                                         or cells_per_worker < 1):  # fmt: skip
        raise ValueError(f"cells_per_worker must be a positive integer or None, got {cells_per_worker!r}")
    if memory_mb is not None and (isinstance(memory_mb, bool) or not isinstance(memory_mb, int) or memory_mb < 0):
        raise ValueError(f"memory_mb must be a whole number of MiB >= 0 (0: no bound) or None, got {memory_mb!r}")
    book = ClaimBook(store, lease_s)
    report = GridReport()
    unique = list({(c.kind, _key(c)): c for c in cells}.values())
    todo = []
    for cell in unique:
        if _stored(store, cell):
            report.skipped += 1
        else:
            todo.append(cell)
    if not todo:
        return report
    runner = {"inline": _Inline, "local": _Local, "ray": _Ray}[backend](workers, threads, address, cells_per_worker, memory_mb)
    try:
        _drive(store, book, runner, todo, workers, retries, report, progress, backend)
    finally:
        runner.close()
    return report


def _key(cell: Cell) -> str:
    return config_key(cell.config)


def _stored(store: ResultStore, cell: Cell) -> bool:
    if cell.artefact:
        return store.artefact(cell.kind, cell.config, cell.code_version) is not None
    return store.get(cell.kind, cell.config, cell.code_version) is not None


def _write(store: ResultStore, cell: Cell, outcome: dict) -> None:
    """A finished cell's record (and artefact), written atomically by the driver with the worker's machine."""
    if cell.artefact:
        data = outcome["result"]["artefact"]
        store.put_artefact(cell.kind, cell.config, lambda path: replace_atomic(path, lambda handle: handle.write(data)),
                           cell.label, outcome["result"].get("summary"), code_version=cell.code_version,
                           machine=outcome["machine"])  # fmt: skip
    else:
        store.put(cell.kind, cell.config, outcome["result"], cell.label, cell.code_version, machine=outcome["machine"])


def _submit_renewing(runner, book: ClaimBook, cell: Cell):
    """``runner.submit(cell)``, the cell's claim renewed every third of a lease while it blocks.

    The inline backend runs the cell inside ``submit``: without this, a cell longer than the lease would look
    abandoned to another driver on the same store, which would run it too. The other backends return at once.
    """
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(book.lease_s / 3):
            book.renew(cell.kind, cell.config)

    heart = threading.Thread(target=beat, name="claim-renewal", daemon=True)
    heart.start()
    try:
        return runner.submit(cell)
    finally:
        stop.set()
        heart.join()


def _drive(store, book, runner, todo, workers, retries, report, progress, backend) -> None:
    waiting = list(todo)  # not yet submitted (or held by another driver)
    attempts: dict[int, int] = {}
    running: dict[Any, Cell] = {}
    last_renew = time.time()
    bar = tqdm(total=len(todo), desc=f"grid ({backend})", unit="cell", disable=not progress)
    try:
        while waiting or running:
            held_elsewhere = 0
            for cell in list(waiting):
                if len(running) >= workers:
                    break
                if _stored(store, cell):  # another driver stored it
                    waiting.remove(cell)
                    report.elsewhere += 1
                    bar.update(1)
                elif book.claim(cell.kind, cell.config):
                    waiting.remove(cell)
                    try:
                        running[_submit_renewing(runner, book, cell)] = cell
                    except BaseException:  # inline: the cell's own error (or an interrupt) ends the grid; its claim goes
                        book.release(cell.kind, cell.config)
                        raise
                else:
                    held_elsewhere += 1
            bar.set_postfix_str(f"running {len(running)}, failed {len(report.failed)}, held elsewhere {held_elsewhere}")
            if not running:  # everything left is in another driver's hands: wait for its records or dead claims
                time.sleep(POLL_S)
                continue
            for handle, outcome in runner.wait(list(running), POLL_S):
                cell = running.pop(handle)
                ident = id(cell)
                if outcome.get("error") is None:
                    _write(store, cell, outcome)
                    report.ran += 1
                    report.seconds[cell.label or _key(cell)[:16]] = outcome["seconds"]
                    book.release(cell.kind, cell.config)
                    bar.update(1)
                    continue
                attempts[ident] = attempts.get(ident, 0) + 1
                if attempts[ident] <= retries:
                    waiting.insert(0, cell)  # keeps its claim: taken again at once
                else:
                    report.failed.append({"label": cell.label, "config": dict(cell.config), "error": outcome["error"],
                                          "attempts": attempts[ident]})  # fmt: skip
                    book.release(cell.kind, cell.config)
                    bar.update(1)
            if time.time() - last_renew > book.lease_s / 3:
                for cell in running.values():
                    book.renew(cell.kind, cell.config)
                last_renew = time.time()
    finally:
        for cell in running.values():
            book.release(cell.kind, cell.config)
        bar.close()


# ------------------------------------------------------------------ backends
def _die_with_driver(driver_pid: int) -> None:
    """A local worker's initializer, light on imports (a task imports what it needs): on Linux the worker is
    sent SIGKILL when the driver dies (a killed driver leaves no orphan running its cells); it exits at once if
    the driver is gone already."""
    import signal

    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # 1: PR_SET_PDEATHSIG
    if os.getppid() != driver_pid:
        os._exit(1)


class _Inline:
    """In this process, one cell at a time (the result is ready when submitted)."""

    def __init__(self, workers, threads, address, cells_per_worker, memory_mb) -> None:
        self._done: dict[int, dict] = {}
        self._next = 0

    def submit(self, cell: Cell):
        self._next += 1
        self._done[self._next] = call_task(cell.task, cell.config, None, None, cell.inputs)  # an error propagates: its traceback is wanted
        return self._next

    def wait(self, handles, timeout):
        return [(h, self._done.pop(h)) for h in handles]

    def close(self) -> None:
        pass


class _Local:
    """A ``spawn`` pool of worker processes, each replaced after ``cells_per_worker`` cells; rebuilt if a worker dies."""

    def __init__(self, workers, threads, address, cells_per_worker, memory_mb) -> None:
        self.workers, self.threads, self.cells_per_worker = workers, threads, cells_per_worker
        self.memory_mb = _bound(memory_mb, workers)
        self.pool = self._pool()

    def _pool(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        context = multiprocessing.get_context("spawn")  # a fresh interpreter: no inherited libsumo state
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=context, max_tasks_per_child=self.cells_per_worker,
                                   initializer=_die_with_driver, initargs=(os.getpid(),))  # fmt: skip

    def submit(self, cell: Cell):
        return self.pool.submit(call_task, cell.task, dict(cell.config), self.threads, self.memory_mb, cell.inputs)

    def wait(self, handles, timeout):
        from concurrent.futures import FIRST_COMPLETED
        from concurrent.futures import wait as wait_futures
        from concurrent.futures.process import BrokenProcessPool

        done, _ = wait_futures(handles, timeout=timeout, return_when=FIRST_COMPLETED)
        out, broken = [], False
        for future in done:
            try:
                out.append((future, future.result()))
            except BrokenProcessPool as err:
                broken = True
                out.append((future, {"error": f"worker process died: {err}"}))
            except Exception as err:  # noqa: BLE001 - the task's own error, reported with its cell
                out.append((future, {"error": f"{type(err).__name__}: {err}"}))
        if broken:  # every future of a broken pool fails; the next submissions need a new one
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._pool()
        return out

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Ray:
    """One Ray task per cell (``max_calls``: ``cells_per_worker``, 0 for no bound)."""

    def __init__(self, workers, threads, address, cells_per_worker, memory_mb) -> None:
        try:
            import ray
        except ImportError as err:
            raise ValueError(RAY_MISSING) from err
        self.ray = ray
        self.started = not ray.is_initialized()
        if self.started:
            address = address or os.environ.get("RAY_ADDRESS")
            kwargs = {"address": address} if address else {"num_cpus": workers}
            ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
        env = {} if threads is None else {"env_vars": {"OMP_NUM_THREADS": str(threads)}}
        memory = {"memory": memory_mb * 2**20} if memory_mb else {}
        self.remote = ray.remote(num_cpus=1, max_calls=cells_per_worker or 0, runtime_env=env or None, **memory)(call_task)
        self.threads, self.memory_mb = threads, _bound(memory_mb, workers)

    def submit(self, cell: Cell):
        return self.remote.remote(cell.task, dict(cell.config), self.threads, self.memory_mb, cell.inputs)

    def wait(self, handles, timeout):
        done, _ = self.ray.wait(handles, num_returns=1, timeout=timeout)
        out = []
        for ref in done:
            try:
                out.append((ref, self.ray.get(ref)))
            except Exception as err:  # noqa: BLE001 - a RayTaskError wraps the task's error; a dead worker too
                cause = getattr(err, "cause", None) or err
                out.append((ref, {"error": f"{type(cause).__name__}: {cause}"}))
        return out

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()
