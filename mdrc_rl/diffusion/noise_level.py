"""Estimate the noise level of an observation when the attack scale is unknown.

Traffic states change little from one decision to the next compared with the noise of an
attack, so the squared difference between the observation and a reference (the last
recovered state) is the clean change plus the noise. With the clean change's mean square
``clean_change_ms`` measured on training data,
``sigma^2 ~ mean((obs - reference)^2) - clean_change_ms`` over the existing channels.

Examples:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> ref = torch.randn(64, 12, 2, generator=g)
    >>> obs = ref + 0.8 * torch.randn(64, 12, 2, generator=g)
    >>> round(float(estimate_noise_level(obs, ref, clean_change_ms=0.0).mean()), 1)
    0.8
"""

from __future__ import annotations

import torch


def estimate_noise_level(
    observation: torch.Tensor,
    reference: torch.Tensor,
    clean_change_ms: float,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-sample noise std (B,) of ``observation`` (B, 12, F) given ``reference`` (B, 12, F)."""
    mask = torch.ones(observation.shape[:-1], dtype=observation.dtype, device=observation.device) if valid is None else valid.to(observation.dtype)
    mask = mask.unsqueeze(-1).expand_as(observation)
    square = ((observation - reference) ** 2 * mask).flatten(1).sum(-1)
    count = mask.flatten(1).sum(-1).clamp(min=1)
    return (square / count - float(clean_change_ms)).clamp(min=0).sqrt()


#: median(|n|) / sigma for Gaussian n: the robust estimate divides by it.
GAUSS_MEDIAN_ABS = 0.6744897501960817


def robust_noise_level(
    observation: torch.Tensor,
    reference: torch.Tensor,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-sample noise std (B,) from the median absolute change, finite by construction.

    ``median(|observation - reference|) / 0.6745`` over the existing channels and features of
    each sample (B, 12, F): an outlier (a stuck or wildly wrong sensor) moves it by at most one
    rank, where the mean square of :func:`estimate_noise_level` follows it. Non-finite values
    in either tensor are left out; a sample with nothing left gets 0. Clean traffic's changes
    between decisions are mostly zero, so a clean sample's estimate is small (measured in
    ``docs/results/blind.md``).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> ref = torch.randn(256, 12, 2, generator=g)
        >>> obs = ref + 2.0 * torch.randn(256, 12, 2, generator=g)
        >>> obs[:, 0, 0] = 1e6  # one broken sensor per sample
        >>> obs[1, 3, 1] = float("nan")
        >>> sigma = robust_noise_level(obs, ref)
        >>> bool(torch.isfinite(sigma).all()), round(float(sigma.median()), 1)
        (True, 2.0)
        >>> float(robust_noise_level(torch.full((1, 12, 2), float("nan")), torch.zeros(1, 12, 2))[0])
        0.0
    """
    diff = (observation - reference).abs().flatten(1)
    keep = torch.isfinite(diff)
    if valid is not None:
        keep = keep & valid.bool().unsqueeze(-1).expand(observation.shape).flatten(1)
    median = diff.masked_fill(~keep, float("nan")).nanmedian(-1).values
    return torch.nan_to_num(median / GAUSS_MEDIAN_ABS, nan=0.0, posinf=0.0, neginf=0.0)


#: The upper quantiles of the changes a blind defense tests besides their median (``quiet_tail``).
TAIL_QUANTILES = (0.75, 0.9)


def quantile_noise_levels(
    observation: torch.Tensor,
    reference: torch.Tensor,
    valid: torch.Tensor | None = None,
    quantiles: tuple[float, ...] = TAIL_QUANTILES,
) -> torch.Tensor:
    """Per-sample noise stds (B, Q), one per quantile of the absolute change, finite by construction.

    Over each sample's ``n`` existing channels and features, element ``k = floor(q (n - 1))`` of the sorted
    absolute changes (the lower quantile, as torch's median is the lower one), divided by the Gaussian
    ``|n|`` quantile at that element's expected position ``(k + 1) / (n + 1)``, so that with 24 elements or
    12 every column estimates the std of Gaussian noise. A perturbation that moves a minority of the
    elements far (under a median alone, half of them go free) lifts the upper columns.
    Non-finite values are left out; a sample with nothing left gets 0.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> ref = torch.zeros(512, 12, 2)
        >>> obs = ref + 2.0 * torch.randn(512, 12, 2, generator=g)
        >>> [round(float(s), 1) for s in quantile_noise_levels(obs, ref).median(0).values]
        [2.0, 2.0]
        >>> obs = ref.clone(); obs[:, :4] = 4.0  # 8 of 24 elements moved by 4: the median sees nothing
        >>> float(robust_noise_level(obs, ref)[0]), [round(float(s), 2) for s in quantile_noise_levels(obs, ref)[0]]
        (0.0, [3.7, 2.85])
    """
    diff = (observation - reference).abs().flatten(1)
    keep = torch.isfinite(diff)
    if valid is not None:
        keep = keep & valid.bool().unsqueeze(-1).expand(observation.shape).flatten(1)
    q = torch.tensor(quantiles, dtype=diff.dtype, device=diff.device)
    levels = torch.nanquantile(diff.masked_fill(~keep, float("nan")), q, dim=-1, interpolation="lower").T
    _, scale = quantile_positions(keep.sum(-1, keepdim=True), quantiles)
    return torch.nan_to_num(levels / scale.to(diff.dtype), nan=0.0, posinf=0.0, neginf=0.0)


def quantile_positions(n: torch.Tensor, quantiles: tuple[float, ...] = TAIL_QUANTILES) -> tuple[torch.Tensor, torch.Tensor]:
    """For ``n`` (…, 1) elements: each quantile's element ``k = floor(q (n - 1))`` (…, Q) of the sorted changes, and the
    Gaussian ``|n|`` quantile at its expected position ``(k + 1) / (n + 1)`` (…, Q, float64) that turns it into a std.

    What :func:`quantile_noise_levels` divides by, and what an attacker who keeps each estimate under a level
    holds the elements up to ``k`` to (``transforms/attacks/envelope.py``).

    Examples:
        >>> ranks, scale = quantile_positions(torch.tensor([[24]]))
        >>> ranks.tolist(), [round(float(x), 3) for x in scale[0]]
        ([[17, 20]], [1.08, 1.405])
    """
    q = torch.tensor(quantiles, dtype=torch.float64, device=n.device)
    n = n.to(torch.float64)
    ranks = torch.floor(q * (n - 1).clamp(min=0))
    return ranks.long(), torch.special.erfinv((ranks + 1) / (n + 1)) * 2**0.5
