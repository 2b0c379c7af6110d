"""The phase layout of :mod:`mdrc_rl.layout` as tensors.

One place builds the (P, 12) matrix of which channels each phase gives green and the (N, P)
availability of each phase at each intersection: the env, the mock env, the offline rebuild of
a recording's controller and the phase-aware attack all use these (``layout.py`` itself stays
free of torch).

Examples:
    >>> from mdrc_rl.layout import PHASES_4
    >>> phase_matrix(PHASES_4)[2].nonzero().flatten().tolist()   # WL_EL
    [0, 3]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mdrc_rl.layout import N_CHANNELS, phase_channels


def phase_matrix(names: Sequence[str]) -> torch.Tensor:
    """(P, 12) float: 1 where phase ``names[p]`` gives green to a channel.

    Args:
        names: Phase names like ``"WT_ET"`` (e.g. ``layout.phase_names(4)``), in row order.

    Raises:
        ValueError: a badly formed phase name.
    """
    matrix = torch.zeros(len(names), N_CHANNELS)
    for p, name in enumerate(names):
        matrix[p, list(phase_channels(name))] = 1.0
    return matrix


def phase_availability(valid: torch.Tensor, matrix: torch.Tensor) -> torch.Tensor:
    """(N, P) bool: a phase is available where it gives green to at least one existing movement.

    Args:
        valid: (N, 12) bool, which movement channels exist at each intersection.
        matrix: (P, 12) from :func:`phase_matrix`.

    Examples:
        >>> from mdrc_rl.layout import PHASES_4
        >>> valid = torch.ones(2, N_CHANNELS, dtype=torch.bool)
        >>> valid[0, :6] = False   # no west and no east approach
        >>> phase_availability(valid, phase_matrix(PHASES_4)).tolist()
        [[False, True, False, True], [True, True, True, True]]
    """
    return (valid.float() @ matrix.T) > 0
