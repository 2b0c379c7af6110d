"""The one libsumo simulation of this process.

libsumo keeps a single global simulation per process, and a second ``libsumo.start``
silently replaces the first. :class:`SumoSimulation` owns that slot: opening a second one
while the first is open raises, and every SUMO failure is re-raised with SUMO's message
after the simulation has been closed, so the slot is never left half-open.
"""

from __future__ import annotations

import os
import signal
import subprocess
import xml.parsers.expat
from collections.abc import Sequence
from pathlib import Path

_OWNER: SumoSimulation | None = None
#: Input files (path, size, mtime) that SUMO has loaded cleanly in a preflight.
_PREFLIGHT_OK: set[tuple] = set()


class SumoError(RuntimeError):
    """SUMO refused to start or failed during a step; the message is SUMO's."""


class SumoInputError(SumoError, ValueError):
    """SUMO refused the input files before the simulation began: bad input, so also a ValueError.

    The ``mdrc`` command then exits 2 with SUMO's message (it names the file and line).
    """


def _libsumo():
    # SUMO_HOME is taken from the eclipse-sumo package so nothing has to be set by hand.
    if "SUMO_HOME" not in os.environ:
        import sumo

        os.environ["SUMO_HOME"] = sumo.SUMO_HOME
    import libsumo

    return libsumo


def sumo_binary() -> str:
    """Path of the ``sumo`` binary shipped with eclipse-sumo."""
    import sumo

    return os.path.join(sumo.SUMO_HOME, "bin", "sumo")


def _malformed_xml(path: str) -> str | None:
    """Why ``path`` is not well-formed XML, or None."""
    parser = xml.parsers.expat.ParserCreate()
    try:
        with open(path, "rb") as fh:
            parser.ParseFile(fh)
    except xml.parsers.expat.ExpatError as err:
        return f"{path} is not well-formed XML ({err})"
    except OSError as err:
        return f"{path} cannot be read ({err})"
    return None


def preflight(args: Sequence[str], inputs: Sequence[str | Path]) -> None:
    """Load the inputs once in a ``sumo`` subprocess before libsumo sees them.

    libsumo crashes the whole Python process on some malformed inputs instead of raising;
    a subprocess crashes alone, and its stderr carries SUMO's message. Each set of input
    files is checked once per process.

    Raises:
        SumoInputError: SUMO reported an error or crashed loading the inputs; the message is
            SUMO's (for a crash, with the files that are not well-formed XML).
    """
    try:
        key = tuple((str(p), os.stat(p).st_size, os.stat(p).st_mtime_ns) for p in inputs)
    except OSError as err:
        raise SumoInputError(f"SUMO failed to start: input file missing ({err})") from err
    if key in _PREFLIGHT_OK:
        return
    begin = args[args.index("-b") + 1] if "-b" in args else "0"
    cmd = [sumo_binary(), *args[1:], "-e", begin]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        message = (proc.stderr or proc.stdout).strip()
        if proc.returncode < 0:
            reasons = [r for r in map(_malformed_xml, map(str, inputs)) if r]
            sig = signal.Signals(-proc.returncode).name
            message = f"sumo crashed ({sig}) loading the inputs. " + (
                "; ".join(reasons) or message or "no message"
            )
        raise SumoInputError(f"SUMO failed to start on {[str(p) for p in inputs]}: {message}")
    _PREFLIGHT_OK.add(key)


class SumoSimulation:
    """Holds libsumo's global simulation for one owner at a time.

    Examples:
        >>> active_simulation() is None
        True
    """

    def __init__(self) -> None:
        self.sumo = _libsumo()
        self.is_open = False

    def start(self, args: Sequence[str], inputs: Sequence[str | Path] = ()) -> None:
        """Start (first call) or reload (later calls) the simulation with SUMO arguments.

        Args:
            args: SUMO's command line, program name first.
            inputs: The input files, checked in a subprocess first (see :func:`preflight`).
        """
        global _OWNER
        if _OWNER is not None and _OWNER is not self:
            raise RuntimeError(
                "libsumo holds one simulation per process and another one is open; close "
                "it first (env.close()) or run this city in its own process (ParallelEnv)"
            )
        preflight(args, inputs)
        try:
            if self.is_open:
                self.sumo.load(list(args[1:]))
            else:
                if self.sumo.simulation.isLoaded():
                    raise RuntimeError(
                        "a libsumo simulation was started outside mdrc_rl in this process; "
                        "close it (libsumo.close()) before creating an env"
                    )
                self.sumo.start([sumo_binary(), *args[1:]])
        except self.sumo.TraCIException as err:
            self._force_close()
            raise SumoError(f"SUMO failed to start: {err}") from err
        except self.sumo.FatalTraCIError as err:
            self._force_close()
            raise SumoError(f"SUMO failed to start: {err}") from err
        self.is_open = True
        _OWNER = self

    def guard(self, err: Exception, what: str) -> SumoError:
        """Close after a SUMO failure and return the error to raise."""
        self._force_close()
        return SumoError(f"SUMO failed during {what}: {err}")

    @property
    def errors(self) -> tuple[type[Exception], ...]:
        return (self.sumo.TraCIException, self.sumo.FatalTraCIError)

    def close(self) -> None:
        """Close the simulation if this object holds it; safe to call twice."""
        global _OWNER
        if self.is_open:
            try:
                self.sumo.close()
            finally:
                self.is_open = False
                if _OWNER is self:
                    _OWNER = None

    def _force_close(self) -> None:
        global _OWNER
        try:
            if self.sumo.simulation.isLoaded():
                self.sumo.close()
        except self.errors:
            pass
        self.is_open = False
        if _OWNER is self:
            _OWNER = None


def active_simulation() -> SumoSimulation | None:
    """The simulation open in this process, if any."""
    return _OWNER
