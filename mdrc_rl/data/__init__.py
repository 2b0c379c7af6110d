"""Real signal-controller event logs (Indiana hi-res / ATSPM) as mdrc_rl observations.

A bottom layer: pure Python, torch and tensordict, importing from mdrc_rl only ``keys`` and
``layout``. One idea per module:

- :mod:`~mdrc_rl.data.events`: read a log CSV into a typed, time-sorted :class:`EventLog`.
- :mod:`~mdrc_rl.data.movements`: which detectors make the 12 movement channels of a signal.
- :mod:`~mdrc_rl.data.binning`: detector counts per bin and each NEMA phase's state.
- :mod:`~mdrc_rl.data.observations`: the TensorDict of counts, valid mask and phase states, and the layout
  phase a signal's green NEMA phases serve.
- :mod:`~mdrc_rl.data.vendored`: the UDOT logs shipped in ``real/``, checked by sha256.

Examples:
    >>> from mdrc_rl.data import SIGNAL_7115, read_event_log, real_log_path, to_tensordict
    >>> td = to_tensordict(read_event_log(real_log_path("udot_7115")), SIGNAL_7115, 0.0, 1860)
    >>> td.batch_size
    torch.Size([1860])
"""

from __future__ import annotations

from mdrc_rl.data.binning import (
    PhaseState,
    bin_starts,
    detector_counts,
    movement_counts,
    phase_states,
    window,
)
from mdrc_rl.data.events import EventLog, parse_timestamp, read_event_log
from mdrc_rl.data.movements import (
    MOVEMENT_MAPS,
    SIGNAL_6387,
    SIGNAL_7115,
    MovementMap,
    movement_map,
)
from mdrc_rl.data.observations import has_phase_events, layout_phases, to_tensordict
from mdrc_rl.data.vendored import REAL_FILES, real_log_path

__all__ = [
    "MOVEMENT_MAPS",
    "REAL_FILES",
    "SIGNAL_6387",
    "SIGNAL_7115",
    "EventLog",
    "MovementMap",
    "PhaseState",
    "bin_starts",
    "detector_counts",
    "has_phase_events",
    "layout_phases",
    "movement_counts",
    "movement_map",
    "parse_timestamp",
    "phase_states",
    "read_event_log",
    "real_log_path",
    "to_tensordict",
    "window",
]
