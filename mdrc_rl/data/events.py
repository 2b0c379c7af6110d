"""Signal-controller event logs (Indiana hi-res / ATSPM format) read into a typed structure.

A hi-res log is a CSV of one event per row: a signal id, a timestamp (controller local time,
no timezone, 0.1 s resolution), an event code and its parameter. Two header variants are in
use and both are read here; column order does not matter and names match without regard to
case:

- ``SignalIdentifier,TimeStamp,EventCode,EventParam`` (UDOT's older exports), and
- ``LocationIdentifier,EventCode,EventParam,Timestamp`` (UDOT's ATSPM 5 exports).

Timestamps are ``M/D/YYYY H:MM:SS.f`` or ISO ``YYYY-MM-DD HH:MM:SS.f`` (the fraction may be
missing). They are naive local time, so a log that spans a daylight-saving change is off by
an hour across it. A file that breaks any of this raises ``ValueError`` naming the file and
the line, so a truncated download never becomes a quietly shorter log.

Examples:
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "log.csv"
    >>> _ = path.write_text("SignalIdentifier,TimeStamp,EventCode,EventParam\\n"
    ...                     "6387,6/14/2023 12:00:04.4,82,31\\n"
    ...                     "6387,6/14/2023 12:00:01.4,82,22\\n")
    >>> log = read_event_log(path)
    >>> log.signal, log.start.isoformat(), log.time.tolist(), log.param.tolist()
    ('6387', '2023-06-14T12:00:01.400000', [0.0, 3.0], [22, 31])
"""

from __future__ import annotations

import csv
import re
from datetime import datetime, timedelta
from pathlib import Path
from typing import NamedTuple

import torch

# Event codes of the Indiana hi-res enumeration that this package reads.
#: Phase begin green (parameter: the NEMA phase).
PHASE_BEGIN_GREEN = 1
#: Phase begin yellow clearance.
PHASE_BEGIN_YELLOW = 8
#: Phase begin red clearance.
PHASE_BEGIN_RED_CLEARANCE = 10
#: Phase end red clearance: the phase rests in red until its next green.
PHASE_END_RED_CLEARANCE = 11
#: Detector off (parameter: the detector channel).
DETECTOR_OFF = 81
#: Detector on: one actuation, a vehicle on a pulse-mode count channel.
DETECTOR_ON = 82
#: Coordination pattern change (parameter: the pattern number).
PATTERN_CHANGE = 131

#: Accepted column names (lower case) for each role, in the order they are tried.
_COLUMNS = {
    "signal": ("signalidentifier", "locationidentifier"),
    "time": ("timestamp",),
    "code": ("eventcode",),
    "param": ("eventparam",),
}
_EXPECTED_HEADER = (
    "SignalIdentifier (or LocationIdentifier), TimeStamp, EventCode, EventParam, in any order"
)
_US_TIME = re.compile(
    r"(\d{1,2})/(\d{1,2})/(\d{4}) (\d{1,2}):(\d{2}):(\d{2})(?:\.(\d{1,6}))?", re.ASCII
)
# Parsed by hand: Python 3.10's fromisoformat takes no 1-digit fraction ("15:00:00.1").
_ISO_TIME = re.compile(
    r"(\d{4})-(\d{2})-(\d{2})[T ](\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,6}))?", re.ASCII
)
_INTEGER = re.compile(r"\d+", re.ASCII)
_MICROSECOND = timedelta(microseconds=1)


class EventLog(NamedTuple):
    """The events of one signal, sorted by time.

    Attributes:
        source: The file the log was read from.
        signal: The signal's identifier, as the file spells it.
        start: The time of the earliest event (controller local time, naive): time 0.
        time: Seconds since ``start``, float64 (E,), non-decreasing; events that share a
            timestamp keep their order in the file.
        code: The event codes, int64 (E,).
        param: The event parameters (a detector channel, a phase, a pattern), int64 (E,).
    """

    source: str
    signal: str
    start: datetime
    time: torch.Tensor
    code: torch.Tensor
    param: torch.Tensor

    @property
    def end(self) -> float:
        """Seconds from ``start`` to the last event."""
        return float(self.time[-1])

    def seconds_since_start(self, when: datetime | float) -> float:
        """``when`` as seconds since :attr:`start` (a number is taken to be that already).

        Examples:
            >>> from datetime import datetime
            >>> log = EventLog("x.csv", "1", datetime(2023, 6, 14, 8), *[torch.zeros(1)] * 3)
            >>> log.seconds_since_start(datetime(2023, 6, 14, 8, 1, 0, 500000))
            60.5
        """
        if isinstance(when, datetime):
            return ((when - self.start) // _MICROSECOND) / 1e6
        if isinstance(when, bool) or not isinstance(when, int | float):
            raise TypeError(
                f"a time must be a datetime or seconds since the log's start, got {when!r}"
            )
        return float(when)


def parse_timestamp(text: str) -> datetime:
    """A hi-res timestamp: ``M/D/YYYY H:MM:SS[.f]`` or ``YYYY-MM-DD[T ]HH:MM:SS[.f]`` (naive).

    Raises:
        ValueError: ``text`` is neither, or names no real instant (6/31); the message quotes
            it and the formats expected.

    Examples:
        >>> parse_timestamp("6/14/2023 8:00:59.8").isoformat()
        '2023-06-14T08:00:59.800000'
        >>> parse_timestamp("2024-05-13 15:00:00.1").isoformat()
        '2024-05-13T15:00:00.100000'
    """
    text = text.strip()
    us, iso = _US_TIME.fullmatch(text), _ISO_TIME.fullmatch(text)
    try:
        if us or iso:
            if us:
                month, day, year, hour, minute, second, fraction = us.groups()
            else:
                year, month, day, hour, minute, second, fraction = iso.groups()
            micro = int((fraction or "0").ljust(6, "0"))
            return datetime(
                int(year), int(month), int(day), int(hour), int(minute), int(second), micro
            )
    except ValueError:
        pass  # a day, hour or month out of range: same message as any other bad timestamp
    raise ValueError(
        f"unparseable timestamp {text!r}; expected M/D/YYYY H:MM:SS.f "
        f"(e.g. 6/14/2023 16:00:01.4) or YYYY-MM-DD HH:MM:SS.f"
    )


def _header_columns(header: list[str], where: str) -> dict[str, int]:
    names = [name.strip().lower() for name in header]
    found, missing = {}, []
    for role, accepted in _COLUMNS.items():
        hits = [names.index(a) for a in accepted if a in names]
        if hits:
            found[role] = hits[0]
        else:
            missing.append(accepted[0])
    if missing:
        raise ValueError(
            f"{where}: missing column(s) {', '.join(missing)}; expected the columns "
            f"{_EXPECTED_HEADER}, got {header}"
        )
    return found


def _integer(text: str, column: str, where: str) -> int:
    text = text.strip()
    if not _INTEGER.fullmatch(text):
        raise ValueError(f"{where}: {column} {text!r} is not a non-negative integer")
    return int(text)


def read_event_log(path: str | Path, signal: str | None = None) -> EventLog:
    """Read a hi-res event log CSV, sorted by time.

    Args:
        path: The CSV file (UTF-8, an optional byte-order mark; blank lines are skipped).
        signal: Keep only this signal's rows. Needed when a file holds several signals.

    Returns:
        An :class:`EventLog` of the file's events (of ``signal``, if given) in time order.

    Raises:
        ValueError: the file is missing, empty, not UTF-8, lacks a column, or has a row with
            the wrong number of fields, an unparseable timestamp or a non-integer code or
            parameter (the message names the file and the line); it holds several signals
            and ``signal`` is not given; or no event is left.

    Examples:
        >>> from mdrc_rl.data.vendored import real_log_path
        >>> log = read_event_log(real_log_path("udot_7115"))
        >>> log.signal, str(log.start), round(log.end, 1), log.code.numel()
        ('7115', '2023-06-14 08:00:00', 1859.8, 15214)
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no event log at {path}")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = _read_rows(csv.reader(fh), path)
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path} is not a UTF-8 text file (an event log CSV expected): {err}"
        ) from None
    except csv.Error as err:
        raise ValueError(f"{path}: not a readable CSV file: {err}") from None
    signals = sorted({row[0] for row in rows})
    if signal is not None:
        rows = [row for row in rows if row[0] == str(signal)]
        if not rows:
            raise ValueError(f"{path} has no events of signal {signal!r}; it holds {signals}")
    elif len(signals) > 1:
        raise ValueError(f"{path} holds several signals {signals}; choose one with signal=...")
    start = min(row[1] for row in rows)
    micros = torch.tensor([(row[1] - start) // _MICROSECOND for row in rows], dtype=torch.int64)
    micros, order = torch.sort(micros, stable=True)  # stable: ties keep the file's order
    return EventLog(
        source=str(path),
        signal=rows[0][0],
        start=start,
        time=micros.to(torch.float64) / 1e6,
        code=torch.tensor([row[2] for row in rows], dtype=torch.int64)[order],
        param=torch.tensor([row[3] for row in rows], dtype=torch.int64)[order],
    )


def _read_rows(reader, path: Path) -> list[tuple[str, datetime, int, int]]:
    """(signal, timestamp, code, param) per data row, every field checked."""
    header = next((row for row in reader if row), None)
    if header is None:
        raise ValueError(f"{path} is empty: expected a header line ({_EXPECTED_HEADER}) and events")
    columns = _header_columns(header, f"{path}, line {reader.line_num}")
    rows = []
    for fields in reader:
        if not fields:
            continue
        where = f"{path}, line {reader.line_num}"
        if len(fields) != len(header):
            raise ValueError(
                f"{where}: expected {len(header)} fields ({','.join(header)}), got "
                f"{len(fields)}: {','.join(fields)!r} (a truncated or corrupt line)"
            )
        try:
            stamp = parse_timestamp(fields[columns["time"]])
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
        rows.append(
            (
                fields[columns["signal"]].strip(),
                stamp,
                _integer(fields[columns["code"]], "EventCode", where),
                _integer(fields[columns["param"]], "EventParam", where),
            )
        )
    if not rows:
        raise ValueError(f"{path} has a header but no events")
    return rows
