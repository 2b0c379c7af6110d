"""An attack on the loops, not on the lane sensors: the conservation anchor's open side.

The defense's :class:`~mdrc_rl.transforms.conservation.RoadAnchor` integrates each road's entry
and stop-bar counts and guards them by each junction's balance, which only has a lower check
(trips that end at a stop line make its upper side drift). A stop-bar loop that counts too many
therefore passes every check and lowers the road's count, and the defense's box then cuts true
vehicles off the approach: the anchor turned against the controller. Undefended, or with a
defense that does not read the loops, this attack does nothing (the controller never sees them).

Examples:
    >>> from torchrl.envs import TransformedEnv
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> env = TransformedEnv(MockSignalEnv(road_flows=True), LoopTamperAttack(3.0))
    >>> td = env.rollout(2)
    >>> roads = td["next", "roads"]
    >>> inner = (roads["upstream"][0] >= 0) & (roads["downstream"][0] >= 0)
    >>> bool((roads["left"][:, inner] >= 3).all()), bool(torch.equal(td["agents", "observation"], td["agents", "observation_clean"]))
    (True, True)
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import LoopTamperConfig
from mdrc_rl.transforms.attacks.base import ObservationAttack
from mdrc_rl.transforms.attacks.registry import register_attack


def _loop_label(cfg) -> str:
    return f"loop_tamper_{float(cfg.get('scale', 2.0)):g}"


@register_attack("loop_tamper", LoopTamperConfig, seeded=False, label=_loop_label)
class LoopTamperAttack(ObservationAttack):
    """Every road with a controlled intersection at both ends: its stop-bar count raised by ``scale`` per decision.

    Args:
        scale: Vehicles per decision (finite, >= 0); rounded to whole vehicles, as a loop counts.

    Raises:
        ValueError: a negative or non-finite scale.
        KeyError: the TensorDict has no road flows (the env needs ``road_flows=True``).
    """

    reads = (*ObservationAttack.reads, keys.ROAD_LEFT, keys.ROAD_UPSTREAM, keys.ROAD_DOWNSTREAM)
    writes = (*ObservationAttack.writes, keys.ROAD_LEFT)

    def __init__(self, scale: float = 2.0) -> None:
        super().__init__()
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale < 0:
            raise ValueError(f"scale must be a finite number of vehicles >= 0, got {scale!r}")
        self.scale = float(scale)

    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        if td.get(keys.ROADS, None) is None:
            raise KeyError(f"{type(self).__name__} tampers with the road flows ({keys.ROADS!r}): make the env with road_flows=True")
        left = td.get(keys.ROAD_LEFT)
        inner = (td.get(keys.ROAD_UPSTREAM) >= 0) & (td.get(keys.ROAD_DOWNSTREAM) >= 0)
        extra = torch.where(inner, torch.full_like(left, round(self.scale)), torch.zeros_like(left))
        td.set(keys.ROAD_LEFT, left + extra)
        return td

    def __repr__(self) -> str:
        return f"{type(self).__name__}(scale={self.scale:g})"
