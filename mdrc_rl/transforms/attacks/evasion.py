"""``EvasionAttack`` (``attack=evade``): perturbations that keep the defense's own detectors quiet.

The attacker reads the defense's settings (docs/adaptive_attacks.md, "Attacks on the detectors"):
every decision it proposes a perturbation and cuts it to the
:class:`~mdrc_rl.transforms.attacks.envelope.DetectorEnvelope` of the defense's checks (the trust
radius, the sanity bounds, the consistency threshold, the blind estimate's quiet level, the
loops' conservation bound, the stuck-zero checks), so that a blind defense passes the reading on,
or recovers it with every channel trusted. ``method`` says how it proposes:

- ``pgd``: signed-gradient ascent on the controller's clean choice through ``defense ->
  controller`` (BPDA, EOT over the defense's sampler noise with ``eot`` > 1, as
  :class:`~mdrc_rl.transforms.attacks.white_box.WhiteBoxPGDAttack`), every iterate cut to the envelope:
  the combination of all the checks' evasions with EOT-PGD.
- ``query``: ``queries`` random vertices of the ball (``sparse``: k random elements per
  intersection at the full budget), each cut to the envelope, the one that moves the defended
  controller's choice kept per intersection: no gradient through the sampler.
- ``hold``: the phase-aware hold pattern (``+scale`` on the phase in force, ``-scale`` elsewhere)
  cut to the envelope, no queries. Under the quiet level it moves the reading by at most the
  allowed change per decision from the last recovered state; a defense that passes the reading on
  records it as the next reference, so the pattern builds up over decisions, as a slow drift does.

``sparse`` k lets the k largest elements of each proposal per intersection move (the rest stay at
their clean values, and the quiet level is kept with those k alone). The perturbation stays within ``|delta| <= scale`` of the clean
reading on existing channels. Without a defense (or with one that has none of the checks) the
envelope is the l-inf ball and the attack is plain PGD, random search or the pattern.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from mdrc_rl.controllers.rule_based import MaxPressure
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> env = MockSignalEnv(n_agents=3)
    >>> policy = TensorDictModule(MaxPressure(env.phase_matrix, 0, env.phase_available),
    ...     in_keys=[("agents", "observation")], out_keys=[("agents", "action_value"), ("agents", "action")])
    >>> td = EvasionAttack(policy, scale=4.0, method="hold")(env.reset())
    >>> delta = td["agents", "observation"] - td["agents", "observation_clean"]
    >>> bool(delta.abs().max() <= 4.0)
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import EVADE_METHODS, EvasionAttackConfig
from mdrc_rl.transforms.attacks.base import (
    ObservationAttack,
    check_policy,
    check_scale,
    valid_channels,
)
from mdrc_rl.transforms.attacks.envelope import DetectorEnvelope
from mdrc_rl.transforms.attacks.policy_aware import finite
from mdrc_rl.transforms.attacks.registry import register_attack
from mdrc_rl.transforms.attacks.structured import phase_channel_matrix, served_signs
from mdrc_rl.transforms.attacks.white_box import (
    QUERY_INPUTS,
    check_count,
    check_defense,
    choice_loss,
    default_step_size,
    differentiable_defense,
    query,
    signed_gradient_ascent,
)


def _evade_label(cfg) -> str:
    label = f"evade_{cfg.get('method', 'pgd')}_{float(cfg.get('scale', 4.0))}"
    if int(cfg.get("sparse", 0)):
        label += f"_k{int(cfg['sparse'])}"
    if cfg.get("checks") is not None:
        label += "_" + "-".join(cfg["checks"])
    if float(cfg.get("margin", 0.9)) != 0.9:
        label += f"_m{float(cfg['margin']):g}"
    if int(cfg.get("eot", 1)) > 1:
        label += f"_eot{int(cfg['eot'])}"
    return label


@register_attack("evade", EvasionAttackConfig, queries_policy=True, given=("defense",), label=_evade_label)
class EvasionAttack(ObservationAttack):
    """Proposes perturbations and cuts them to the defense's detector envelope (module docstring).

    Args:
        policy: The controller (a TensorDictModule writing ``action_value`` and ``action``).
        scale: Radius of the l-infinity ball (sensor units).
        defense: The defense in front of the controller (what ``make_defense`` built), or None.
        method: ``pgd``, ``query`` or ``hold``.
        checks: The checks to stay inside (None: all the defense has).
        margin: Share of each threshold used, in (0, 1].
        sparse: At most this many elements per intersection perturbed (0: all).
        steps: ``pgd``: gradient steps per decision.
        eot: ``pgd``: draws of the defense's sampler noise per step.
        queries: ``query``: candidates per decision.
        seed: Seed of the attacker's draws (random starts, candidates, its forecast, EOT).
        generator: A ``torch.Generator`` instead of a seed.
    """

    reads = tuple(dict.fromkeys((*ObservationAttack.reads, *QUERY_INPUTS)))

    def __init__(self, policy, scale: float = 4.0, defense=None, method: str = "pgd", checks=None, margin: float = 0.9,
                 sparse: int = 0, steps: int = 10, eot: int = 1, queries: int = 32, seed: int | None = None,
                 generator: torch.Generator | None = None) -> None:  # fmt: skip
        super().__init__(seed=seed, generator=generator)
        if method not in EVADE_METHODS:
            raise ValueError(f"unknown method {method!r}; expected one of {EVADE_METHODS}")
        if isinstance(sparse, bool) or not isinstance(sparse, int) or sparse < 0:
            raise ValueError(f"sparse must be a whole number of elements >= 0 (0: all), got {sparse!r}")
        self.policy, self.defense, self.scale = check_policy(policy), check_defense(defense), check_scale(scale)
        self.method, self.sparse = method, sparse
        self.steps, self.eot, self.queries = check_count("steps", steps), check_count("eot", eot), check_count("queries", queries)
        self.envelope = DetectorEnvelope(self.defense, self.scale, checks, margin, generator=self.generator)
        self.register_buffer("phase_matrix", phase_channel_matrix(), persistent=False)
        self.last_inside: dict[str, torch.Tensor] = {}
        self.reset_stats()

    def reset_stats(self) -> None:
        """Zero :attr:`stats`: intersection-decisions attacked, inside every check, and abstained (left clean)."""
        self.stats = {"intersection_decisions": 0, "inside": 0, "abstained": 0}

    # ------------------------------------------------------------------ proposals
    def _cut(self, ctx, observation: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """The perturbation ``delta`` (maybe with candidate dims) kept sparse and cut to the envelope."""
        if not self.sparse:
            return self.envelope.project(ctx, observation + delta) - observation
        flat = delta.flatten(-2)
        k = min(self.sparse, flat.shape[-1])
        free = torch.zeros_like(flat, dtype=torch.bool).scatter_(-1, flat.abs().topk(k, dim=-1).indices, True)
        return self.envelope.project(ctx, observation + delta, free.reshape(delta.shape)) - observation

    def _hold(self, td, observation, valid) -> torch.Tensor:
        signs = served_signs(self.phase_matrix, td.get(keys.PHASE).argmax(-1), observation)  # the phase in force
        return self.scale * signs.unsqueeze(-1).expand_as(observation) * valid

    def _search(self, ctx, base, observation, valid, a0, q0) -> torch.Tensor:
        shape = (self.queries, *observation.shape)
        signs = 1.0 - 2.0 * (self.draw("uniform", shape, observation) < 0.5).to(observation.dtype)
        delta = self.scale * signs * valid
        if self.sparse:  # k random elements per intersection at the full budget
            noise = self.draw("uniform", shape, observation).flatten(-2)
            keep = torch.zeros_like(noise, dtype=torch.bool).scatter_(-1, noise.topk(min(self.sparse, noise.shape[-1]), -1).indices, True)
            delta = delta * keep.reshape(shape).to(delta.dtype)
        delta = self._cut(ctx, observation, delta)
        cand = base.expand(self.queries, *base.batch_size)
        cand.set(keys.OBSERVATION, observation + delta)
        with differentiable_defense(self.defense, self.generator):  # the attacker's draws, never the defense's
            out = cand if self.defense is None else self.defense(cand)
            out = self.policy(out)
        loss = choice_loss("margin", out.get(keys.ACTION_VALUE), a0, q0)
        score = (out.get(keys.ACTION) != a0).to(loss.dtype) + 0.5 * loss / (1.0 + loss.abs())  # (m, …, N)
        best = score.argmax(0)
        return delta.gather(0, best[None, ..., None, None].expand(1, *observation.shape)).squeeze(0)

    def _pgd(self, ctx, base, observation, valid, a0, q0) -> torch.Tensor:
        def objective(delta):
            out = query(self.policy, self.defense, base, observation + delta, self.eot, self.generator)
            loss = choice_loss("margin", out.get(keys.ACTION_VALUE), a0, q0).mean(0)
            left = (out.get(keys.ACTION) != a0).to(loss.dtype).mean(0)
            tie = loss.detach()
            return loss, left + 0.5 * tie / (1.0 + tie.abs())

        start = self._cut(ctx, observation, self.scale * (2.0 * self.draw("uniform", observation.shape, observation) - 1.0) * valid)
        return signed_gradient_ascent(objective, start, self.scale, valid, self.steps, default_step_size(None, self.scale, self.steps),
                                      projection=lambda d: self._cut(ctx, observation, d))  # fmt: skip

    # ------------------------------------------------------------------ the attack
    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        valid = valid_channels(td, observation)
        ctx = self.envelope.prepare(td)
        if self.method == "hold":
            delta = self._cut(ctx, observation, self._hold(td, observation, valid))
        else:
            base = td.select(*QUERY_INPUTS, strict=False)
            with torch.no_grad():
                clean = self.policy(base.clone())
            a0, q0 = clean.get(keys.ACTION), finite(clean.get(keys.ACTION_VALUE))
            if self.method == "query":
                with torch.no_grad():
                    delta = self._search(ctx, base, observation, valid, a0, q0)
            else:
                delta = self._pgd(ctx, base, observation, valid, a0, q0)
        attacked = observation + delta.detach()
        passed = self.envelope.inside(ctx, attacked)
        inside = torch.ones(attacked.shape[:-2], dtype=torch.bool, device=attacked.device)
        for ok in passed.values():
            inside = inside & ok
        self.stats["intersection_decisions"] += int(inside.numel())
        self.stats["inside"] += int(inside.sum())
        self.stats["abstained"] += int((delta == 0).flatten(-2).all(-1).sum())
        #: The last decision's checks, (…, N) bool each, as :meth:`DetectorEnvelope.inside` evaluates them.
        self.last_inside = passed
        td.set(keys.OBSERVATION, attacked)
        return td

    def __repr__(self) -> str:
        defense = "none" if self.defense is None else type(self.defense).__name__
        sparse = f", sparse={self.sparse}" if self.sparse else ""
        return (f"EvasionAttack(scale={self.scale}, method={self.method!r}, checks={list(self.envelope.checks)}"
                f"{sparse}, defense={defense})")  # fmt: skip
