"""History poisoning: spend the budget over several decisions to pull the defense's history off the truth.

A recovery conditions every decision on its own last recovered states (MDRC's FIFO) and
judges the noise by the change since the last of them. An attacker who moves slowly stays
below that estimate, so the defense stores the corrupted state as history and then anchors
the next recoveries on it. The budget at the episode's decision t (t = 0 at the reset) is

    budget_t = scale * min(1, (t + 1) / ramp_decisions)

- ``method="drift"``: ``sign * budget_t`` on every existing channel of the chosen features,
  a bias that ramps up by ``scale / ramp_decisions`` per decision and then stays at
  ``scale``. Needs nothing of the defense.
- ``method="lookahead"``: PGD within the ``budget_t`` ball that maximises the squared
  deviation from the truth of the state the defense will recover now, the state that enters
  its history and conditions the next decision (a one-step look-ahead at the history;
  gradients through the defense's differentiable direct calls, BPDA through clamps, EOT as
  :mod:`~mdrc_rl.transforms.attacks.white_box`). Without a defense, what enters the history
  is what is received, and the search spends the budget on a vertex of the ball.

The decision count is episode state: inside an env a reset starts it at 0 and every step
advances it (per sub-env of a batched env); a direct call reads it (0 outside an episode)
and never changes it. The phase, ``valid`` and the clock are never touched.

Examples:
    >>> from torchrl.envs import TransformedEnv
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> env = TransformedEnv(MockSignalEnv(n_agents=2), HistoryPoisoningAttack(4.0, ramp_decisions=4))
    >>> td = env.rollout(6)
    >>> delta = td["agents", "observation"] - td["agents", "observation_clean"]
    >>> [round(float(d), 4) for d in delta[:, 1, 0, 0]]
    [1.0, 2.0, 3.0, 4.0, 4.0, 4.0]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import POISON_METHODS as METHODS
from mdrc_rl.configs.groups import HistoryPoisoningConfig
from mdrc_rl.transforms.attacks.base import ObservationAttack, check_scale, valid_channels
from mdrc_rl.transforms.attacks.registry import register_attack
from mdrc_rl.transforms.attacks.structured import (
    check_features,
    check_sign,
    feature_mask,
    features_label,
)
from mdrc_rl.transforms.attacks.white_box import (
    QUERY_INPUTS,
    check_count,
    check_defense,
    default_step_size,
    query,
    signed_gradient_ascent,
    start_delta,
)
from mdrc_rl.transforms.state_transform import fits


def _poison_label(cfg) -> str:
    method = cfg.get("method", "drift")
    label = f"poison_{method}_{float(cfg.get('scale', 4.0))}_r{int(cfg.get('ramp_decisions', 8))}"
    if method == "drift":
        return label + ("_neg" if int(cfg.get("sign", 1)) < 0 else "") + features_label(cfg)
    label += f"_s{int(cfg.get('steps', 10))}"
    if int(cfg.get("eot", 1)) > 1:
        label += f"_eot{int(cfg['eot'])}"
    return label + ("" if cfg.get("step_size") is None else f"_a{float(cfg['step_size']):g}")


@register_attack("history_poison", HistoryPoisoningConfig, given=("defense",), label=_poison_label)
class HistoryPoisoningAttack(ObservationAttack):
    """A budget ramped over ``ramp_decisions`` decisions, spent as a drift or a look-ahead PGD.

    Args:
        scale: Radius k of the l-infinity ball once the ramp is over (sensor units).
        ramp_decisions: Decisions the budget takes to reach ``scale`` (1: all at once).
        method: ``drift`` or ``lookahead`` (module docstring).
        defense: The defense whose history is poisoned (``lookahead``; a transform called
            directly), or None.
        sign: ``drift``: +1 (readings drift up) or -1 (down).
        features: ``drift``: indices of the drifted features (None: all).
        steps: ``lookahead``: gradient steps per decision.
        step_size: ``lookahead``: size of a signed step (None: 2.5 * budget / steps).
        random_start: ``lookahead``: start from a uniform draw inside the ball.
        eot: ``lookahead``: draws of the defense's sampler noise averaged per step.
        seed: Seed of the random start and the EOT draws.
        generator: A ``torch.Generator`` instead of a seed.
    """

    reads = tuple(dict.fromkeys((*ObservationAttack.reads, *QUERY_INPUTS)))

    def __init__(
        self,
        scale: float = 4.0,
        ramp_decisions: int = 8,
        method: str = "drift",
        defense=None,
        sign: int = 1,
        features: Sequence[int] | None = None,
        steps: int = 10,
        step_size: float | None = None,
        random_start: bool = True,
        eot: int = 1,
        seed: int | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(seed=seed, generator=generator)
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
        self.scale, self.ramp_decisions = check_scale(scale), check_count("ramp_decisions", ramp_decisions)
        self.method, self.defense = method, check_defense(defense)
        self.sign, self.features = check_sign(sign), check_features(features)
        self.steps, self.eot = check_count("steps", steps), check_count("eot", eot)
        if step_size is not None:
            default_step_size(step_size, self.scale, self.steps)  # checks it
        self.step_size, self.random_start = step_size, bool(random_start)

    # ------------------------------------------------------------------ the episode's clock
    def decision(self, observation: torch.Tensor) -> torch.Tensor:
        """(*env batch) decisions since the reset, broadcast to ``observation``'s batch (0 outside an episode)."""
        lead = observation.shape[:-3]
        kept = None if self._episode is None else self._episode.get("decision")
        if kept is not None and fits(kept.shape, lead):
            return kept.expand(lead)
        return torch.zeros(lead, dtype=torch.long, device=observation.device)

    def budget(self, observation: torch.Tensor) -> torch.Tensor:
        """(…, 1, 1, 1) this decision's radius."""
        t = self.decision(observation).to(observation.dtype)
        ramp = (t + 1.0).div(self.ramp_decisions).clamp(max=1.0)
        return (self.scale * ramp).reshape(*ramp.shape, 1, 1, 1)

    def advance(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        now = self.decision(observation)
        td = self.transform_state(td)
        self._episode = {"decision": now + 1}
        return td

    # ------------------------------------------------------------------ the attack
    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        valid = valid_channels(td, observation)
        budget = self.budget(observation)
        if self.method == "drift":
            delta = self.sign * budget * feature_mask(self.features, observation) * valid
        else:
            delta = self._lookahead(td, observation, valid, budget)
        td.set(keys.OBSERVATION, observation + delta)
        return td

    def _lookahead(self, td, observation, valid, budget) -> torch.Tensor:
        base = td.select(*QUERY_INPUTS, strict=False)
        truth = td.get(keys.OBSERVATION_CLEAN)

        def objective(delta):
            recovered = query(None, self.defense, base, observation + delta, self.eot, self.generator).get(keys.OBSERVATION)
            deviation = ((recovered - truth) ** 2 * valid).sum((-2, -1)).mean(0)  # (…, N)
            return deviation, deviation

        # The step scales with each row's budget: 2.5 * budget / steps unless given.
        step = self.step_size if self.step_size is not None else 2.5 * budget / self.steps
        start = start_delta(self, observation, valid, budget)
        return signed_gradient_ascent(objective, start, budget, valid, self.steps, step)

    def __repr__(self) -> str:
        return f"HistoryPoisoningAttack(scale={self.scale}, ramp_decisions={self.ramp_decisions}, method={self.method!r})"
