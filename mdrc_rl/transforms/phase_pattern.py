"""The phase test: how much of what a recovery removed from a reading is a pattern aligned with a phase.

A pressure controller compares the phases' summed readings, so the perturbation that moves it
most per unit of budget is aligned with a phase: ``+a`` on the channels one phase serves and
``-a`` on every other channel (the phase-aware pattern, docs/hardening.md). A recovery that
shrinks that reading towards its prior removes most of it, and the trust box around the reading
then keeps every remaining error on the attacker's side (the box's edge is the truth): the
pattern's error survives one-sided. The test looks at the whole intersection at once instead of
at each element: per intersection it fits what the recovery removed, ``received - recovered``,
over the trusted channels and every feature, as ``a * s_p + c`` for each phase ``p``'s sign
vector ``s_p`` (+1 on the channels it serves, -1 elsewhere) and a common offset ``c`` (least
squares), and takes the phase whose fit explains most of it. Clean traffic a blind recovery passes on
fits 0; noise fits its projection on a direction, with a large spread about the fit, where the
elements of a pattern agree: the test asks both for an amplitude above its threshold and for a t
statistic (the amplitude over its standard error) above :data:`PATTERN_T`. Where both hold, the pattern ``a * s_p`` (capped at the
trust radius) is taken out of the reading, the recovery runs again on what is left, and the
trust box is centred on it: the common offset stays for the recovery's other checks.

The offset test reads the same fit for the other thing every element agrees on: a common offset
``c_f`` per feature (a constant bias or a slow drift on every channel), which a pressure
controller barely notices where its phases compare sums over as many channels, and which a
denoising recovery turns into an error that it does notice. Where ``|c_f|`` exceeds its
threshold and its t statistic :data:`OFFSET_T`, the offset (capped at the trust radius) is taken
out with the pattern, and the reading recovered again from what is left.

Examples:
    >>> import torch
    >>> signs = phase_signs(torch.float32)
    >>> signs.shape
    torch.Size([8, 12])
    >>> residual = (3.0 * signs[0]).reshape(1, 12, 1).expand(1, 12, 2) + 1.0  # a pattern on phase 0, offset 1
    >>> amplitude, phase, _ = fit_phase_pattern(residual, torch.ones(1, 12, dtype=torch.bool))
    >>> round(float(amplitude[0]), 4), int(phase[0])
    (3.0, 0)
    >>> shift = phase_pattern_shift(residual, torch.ones(1, 12, dtype=torch.bool), threshold=2.0, cap=4.0)
    >>> bool(torch.allclose(residual - shift, torch.ones(1, 12, 2)))
    True
    >>> shift, _, offset_hit = removed_shift(residual, torch.ones(1, 12, dtype=torch.bool), 2.0, 0.5, cap=4.0)
    >>> bool(torch.allclose(residual - shift, torch.zeros(1, 12, 2), atol=1e-5)), offset_hit.tolist()
    (True, [[True, True]])
"""

from __future__ import annotations

import torch

from mdrc_rl.layout import PHASES_8
from mdrc_rl.phases import phase_matrix

#: The t statistic a pattern must exceed besides the amplitude threshold. Chosen on jinan_2 and cologne8 only
#: (Advanced-MaxPressure, seed 0, the default's own residuals: ``python scripts/phase_test_tuning.py``,
#: docs/results/phase_test_tuning.md): under Gaussian, uniform and MinQ noise at 4.0 the 99.9th percentile of t is
#: 3.8-6.1 and at most 0.2% of the intersection-decisions exceed 6 (MinQ on cologne8, whose candidates are vertices
#: of the ball); under the phase-aware pattern at 4.0 the median is 9.7-16.8 and 85-90% exceed 6.
PATTERN_T = 6.0
#: The t statistic a common offset must exceed besides its threshold (the offset test). Chosen on jinan_2 and
#: cologne8 only (``python scripts/phase_test_tuning.py``, docs/results/phase_test_tuning.md): under Gaussian, uniform
#: and MinQ noise at 4.0 at most 0.1% of the intersection-decisions exceed 6 and at most 0.05% with an offset above
#: 1.0; under the constant bias 4.0 99.7-99.9% do, its median 16.0-16.7.
OFFSET_T = 6.0


#: (8, 12) float64: +1 on the channels each phase of the 8-phase set serves, -1 elsewhere (built once: a step reads it).
_SIGNS = 2.0 * phase_matrix(PHASES_8).to(torch.float64) - 1.0


def phase_signs(dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """(8, 12): +1 on the channels each phase of the 8-phase set serves, -1 elsewhere (the 4-phase set is its first 4)."""
    return _SIGNS.to(dtype=dtype, device=device)


def fit_phase_pattern(residual: torch.Tensor, counted: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per intersection, the amplitude (M,), phase (M,) and t statistic (M,) of the phase pattern that fits ``residual`` best.

    Args:
        residual: (M, 12, F), what the recovery removed (``received - recovered``).
        counted: (M, 12) bool, the channels fitted (trusted and existing).

    Returns:
        ``a`` of the least-squares fit ``residual ~ a * s_p + c`` over the counted channels and every feature, for
        the phase ``p`` whose fit leaves the smallest squared residual, ``p``, and ``|a|`` over its standard error
        (the residual's spread about the fit: a pattern every element agrees with has a large one, noise a small one). A phase whose signs are one value on every counted channel (no
        contrast to fit) gets 0; an intersection with fewer than 2 counted channels gets 0.
    """
    signs = phase_signs(residual.dtype, residual.device)  # (P, 12)
    w = counted.to(residual.dtype).unsqueeze(1)  # (M, 1, 12)
    n = w.sum(-1).clamp(min=1)  # (M, 1)
    features = residual.shape[-1]
    r = residual.sum(-1).unsqueeze(1)  # (M, 1, 12): the F features share the channel's sign
    mean_s = (w * signs).sum(-1) / n  # (M, P)
    mean_r = (w * r).sum(-1) / (n * features)  # (M, 1)
    centred = (signs - mean_s.unsqueeze(-1)) * w  # (M, P, 12)
    var = (centred**2).sum(-1) * features  # (M, P)
    cov = (centred * (r - features * mean_r.unsqueeze(-1))).sum(-1)  # (M, P)
    amplitude = torch.where(var > 1e-6, cov / var.clamp(min=1e-6), torch.zeros_like(cov))
    amplitude = torch.where(n >= 2, amplitude, torch.zeros_like(amplitude))
    explained = amplitude * cov  # the reduction of the squared residual, cov^2 / var
    phase = explained.argmax(-1)
    pick = lambda x: x.gather(-1, phase.unsqueeze(-1)).squeeze(-1)  # noqa: E731
    total = (w.squeeze(1).unsqueeze(-1) * (residual - mean_r.unsqueeze(-1)) ** 2).flatten(1).sum(-1)  # (M,)
    dof = (n.squeeze(-1) * features - 2).clamp(min=1)
    spread = ((total - pick(explained)).clamp(min=0) / dof / pick(var).clamp(min=1e-6)).sqrt()  # std error of a
    a = pick(amplitude)
    t = a.abs() / spread.clamp(min=1e-6)
    return a, phase, torch.where(a != 0, t, torch.zeros_like(t))


def phase_pattern_shift(residual: torch.Tensor, counted: torch.Tensor, threshold: float, cap: float) -> torch.Tensor:
    """(M, 12, F): the phase pattern to take out of each reading, zero where its amplitude is at most ``threshold``
    or its t statistic at most :data:`PATTERN_T` (noise, which every element does not agree with).

    The amplitude is capped at ``cap`` (the trust radius: the pattern an attack within it can put there); only the
    counted channels are shifted.

    Examples:
        >>> residual = torch.randn(3, 12, 2, generator=torch.Generator().manual_seed(0)) * 0.5
        >>> bool((phase_pattern_shift(residual, torch.ones(3, 12, dtype=torch.bool), 2.0, 4.0) == 0).all())
        True
    """
    return _pattern_of_fit(residual, counted, fit_phase_pattern(residual, counted), threshold, cap)


def _pattern_of_fit(residual, counted, fit, threshold: float, cap: float) -> torch.Tensor:
    """:func:`phase_pattern_shift` from a fit already made (``fit``: what :func:`fit_phase_pattern` returned)."""
    amplitude, phase, t = fit
    hit = (amplitude.abs() > float(threshold)) & (t > PATTERN_T)
    if cap > 0:
        amplitude = amplitude.clamp(-float(cap), float(cap))
    signs = phase_signs(residual.dtype, residual.device)[phase]  # (M, 12)
    pattern = torch.where(hit, amplitude, torch.zeros_like(amplitude))[:, None] * signs * counted.to(residual.dtype)
    return pattern.unsqueeze(-1).expand_as(residual)


def fit_offset(residual: torch.Tensor, counted: torch.Tensor, amplitude: torch.Tensor,
               phase: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """Per intersection and feature, the common offset (M, F) of the fit ``residual ~ a * s_p + c_f`` and its t (M, F).

    Args:
        residual: (M, 12, F), what the recovery removed.
        counted: (M, 12) bool, the channels fitted.
        amplitude: (M,), ``a`` of :func:`fit_phase_pattern` (the pattern shares the channel's sign over the features,
            so each feature's own offset leaves it as it is).
        phase: (M,), the phase of that fit.

    Returns:
        ``c_f`` (the counted channels' mean of the feature less ``a`` times the mean sign), and ``|c_f|`` over its
        standard error (the least-squares one, from the spread about the whole fit). 0 with fewer than 2 channels.

    Examples:
        >>> wobble = 0.1 * (-1.0) ** torch.arange(12.0)  # opposite on the two features: no phase pattern
        >>> residual = torch.stack([2.0 + wobble, -1.0 - wobble], -1).unsqueeze(0)  # offsets 2 and -1
        >>> counted = torch.ones(1, 12, dtype=torch.bool)
        >>> a, p, _ = fit_phase_pattern(residual, counted)
        >>> offset, t = fit_offset(residual, counted, a, p)
        >>> [round(float(v), 2) for v in offset[0]], bool((t > OFFSET_T).all())
        ([2.0, -1.0], True)
    """
    dtype, features = residual.dtype, residual.shape[-1]
    signs = phase_signs(dtype, residual.device)[phase]  # (M, 12)
    w = counted.to(dtype)  # (M, 12)
    n = w.sum(-1)  # (M,)
    mean_s = (w * signs).sum(-1) / n.clamp(min=1)
    mean_r = (w.unsqueeze(-1) * residual).sum(1) / n.clamp(min=1).unsqueeze(-1)  # (M, F)
    offset = mean_r - (amplitude * mean_s).unsqueeze(-1)
    fitted = offset.unsqueeze(1) + (amplitude.unsqueeze(-1) * signs).unsqueeze(-1)  # (M, 12, F)
    squares = (w.unsqueeze(-1) * (residual - fitted) ** 2).flatten(1).sum(-1)  # (M,)
    dof = (n * features - 1 - features).clamp(min=1)
    var_s = (w * (signs - mean_s.unsqueeze(-1))).pow(2).sum(-1) * features  # (M,): the pattern's, as fitted
    leverage = torch.where(var_s > 1e-6, mean_s**2 / var_s.clamp(min=1e-6), torch.zeros_like(var_s))
    error = (squares / dof * (1 / n.clamp(min=1) + leverage)).sqrt()  # (M,): the standard error of each c_f
    t = offset.abs() / error.clamp(min=1e-6).unsqueeze(-1)
    enough = (n >= 2).unsqueeze(-1)
    return torch.where(enough, offset, torch.zeros_like(offset)), torch.where(enough, t, torch.zeros_like(t))


def removed_shift(residual: torch.Tensor, counted: torch.Tensor, phase_test: float, offset_test: float,
                  cap: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """What to take out of each reading before it is recovered again: the phase pattern and the common offset.

    Args:
        residual: (M, 12, F), what the recovery removed.
        counted: (M, 12) bool, the channels fitted and shifted.
        phase_test: The pattern's amplitude threshold (:func:`phase_pattern_shift`); 0: no pattern taken out.
        offset_test: The offset's threshold per feature (sensor units; it must also exceed :data:`OFFSET_T` in t);
            0: no offset taken out.
        cap: The largest shift of an element (the trust radius; 0: no cap).

    Returns:
        The shift (M, 12, F), whether the pattern was taken out (M,), whether each feature's offset was (M, F).
    """
    fit = fit_phase_pattern(residual, counted)  # once: the pattern and the offset read the same fit
    amplitude, phase, _ = fit
    features = residual.shape[-1]
    no_offset = torch.zeros(residual.shape[0], features, dtype=torch.bool, device=residual.device)
    if phase_test:
        shift = _pattern_of_fit(residual, counted, fit, phase_test, cap)
        pattern_hit = (shift != 0).flatten(1).any(-1)
    else:
        shift, pattern_hit = torch.zeros_like(residual), torch.zeros_like(no_offset[:, 0])
    if not offset_test:
        return shift, pattern_hit, no_offset
    offset, t_offset = fit_offset(residual, counted, amplitude, phase)
    offset_hit = (offset.abs() > float(offset_test)) & (t_offset > OFFSET_T)
    taken = torch.where(offset_hit, offset, torch.zeros_like(offset))
    shift = shift + taken.unsqueeze(1) * counted.to(residual.dtype).unsqueeze(-1)
    if cap > 0:
        shift = shift.clamp(-float(cap), float(cap))
    return shift, pattern_hit, offset_hit
