"""The one input check every controller that reads sensor values makes: they are finite.

A NaN observation would make a controller's argmax pick phase 0 and +inf the wrong phase
(CoLight would spread it to the neighbours), so a direct call refuses it with the key, the
count and what was expected; in a pipeline, a defense's sanity check
(:class:`~mdrc_rl.transforms.SensorSanityCheck`) turns such readings into failed sensors
before the controller sees them.

Examples:
    >>> import torch
    >>> check_finite(torch.tensor([[1.0, float("nan")]]), "MaxPressure")
    Traceback (most recent call last):
    ...
    ValueError: MaxPressure got 1 non-finite value (NaN or inf) in ('agents', 'observation') of shape (1, 2); expected finite sensor values (put a SensorSanityCheck, or a defense with sanity: true, in front of the controller)
"""

from __future__ import annotations

import torch

from mdrc_rl import keys


def check_finite(observation: torch.Tensor, controller: str, key=keys.OBSERVATION) -> None:
    """Raise ``ValueError`` when ``observation`` holds a NaN or an infinity."""
    if bool(torch.isfinite(observation).all()):
        return
    bad = int((~torch.isfinite(observation)).sum())
    raise ValueError(
        f"{controller} got {bad} non-finite value{'s' if bad > 1 else ''} (NaN or inf) in {key} of shape "
        f"{tuple(observation.shape)}; expected finite sensor values (put a SensorSanityCheck, or a defense "
        "with sanity: true, in front of the controller)"
    )
