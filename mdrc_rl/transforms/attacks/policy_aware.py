"""Policy-aware attacks: MAD and MinQ within the l-infinity ball of radius ``scale``.

The attacker may query the policy (black box, the threat model of the paper): it proposes
candidate corruptions ``s + delta`` with ``|delta| <= scale`` on every existing channel,
asks the policy for its action values and actions on all candidates in one batched call,
and keeps the candidate that serves it best. Candidates are vertices of the ball
(``delta = +-scale`` per channel, where an l-infinity attack bites hardest). ``rounds`` > 1
spends the query budget in rounds: the first draws random vertices, each later one flips
the signs of a random share of the best vertex's channels (1/4, then 1/8, ...), a simple
iterative random search in the spirit of Square Attack. The budget counts candidates;
one more query reads the clean action values.

- :class:`MADAttack` (maximal action difference) keeps the candidate whose action values
  move furthest (L2) from the clean ones; for policies that are not Q-networks (rule-based
  controllers, no ``chosen_action_value``) it first prefers candidates that change the
  action, then the largest score movement.
- :class:`MinQAttack` keeps the candidate that makes the policy take the action with the
  lowest clean action value.

``method="pgd"`` is the white-box variant: projected signed-gradient ascent through the
policy's action values (``pgd_steps`` steps of size 2.5 * scale / steps), for users who
want the strongest attacker; the policy must be differentiable in its observation.

The policy is any TensorDictModule that reads the state and writes
``("agents", "action_value")`` and ``("agents", "action")``: a controller, or a defense
followed by a controller, so the attacker can know the defense. Candidates are selected
per intersection (each intersection gets the candidate best for its own action); with
``per_intersection=False`` one candidate is chosen for the whole network by the summed
score, which suits policies that couple neighbours (CoLight).

Examples:
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from mdrc_rl.controllers.rule_based import MaxPressure
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from tensordict.nn import TensorDictModule
    >>> base = MockSignalEnv(n_agents=3)
    >>> policy = TensorDictModule(MaxPressure(base.phase_matrix, 0, base.phase_available),
    ...     in_keys=[("agents", "observation")], out_keys=[("agents", "action_value"), ("agents", "action")])
    >>> env = TransformedEnv(base, MADAttack(policy, scale=3.5, queries=16, seed=0))
    >>> td = env.reset()
    >>> delta = td["agents", "observation"] - td["agents", "observation_clean"]
    >>> bool(delta.abs().max() <= 3.5)
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import MINQ_OBJECTIVES as OBJECTIVES
from mdrc_rl.configs.groups import QUERY_METHODS as METHODS
from mdrc_rl.configs.groups import PolicyAwareAttackConfig
from mdrc_rl.transforms.attacks.base import (
    ObservationAttack,
    check_policy,
    check_scale,
    valid_channels,
)
from mdrc_rl.transforms.attacks.registry import register_attack

#: The keys a queried policy may read: the sensed state, clock, health mask and, for a
#: defense in the policy, its stored history.
_POLICY_INPUTS = (
    keys.OBSERVATION, keys.PHASE, keys.VALID, keys.SIM_TIME, keys.SENSOR_MASK, keys.RECOVERY_HISTORY,
    keys.ROADS,  # the loops' counts, for a defense that reads them (conservation)
)  # fmt: skip


def finite(values: torch.Tensor) -> torch.Tensor:
    """Action values with masked (infinite) phases set to 0."""
    return torch.where(torch.isfinite(values), values, torch.zeros_like(values))


def round_sizes(queries: int, rounds: int) -> list[int]:
    """Split a query budget into rounds as evenly as possible.

    Examples:
        >>> round_sizes(32, 4), round_sizes(10, 3)
        ([8, 8, 8, 8], [4, 3, 3])
    """
    return [queries // rounds + (1 if i < queries % rounds else 0) for i in range(rounds)]


class _PolicyAttack(ObservationAttack):
    reads = tuple(dict.fromkeys((*ObservationAttack.reads, *_POLICY_INPUTS)))

    def __init__(
        self,
        policy,
        scale: float,
        queries: int = 32,
        rounds: int = 4,
        method: str = "query",
        pgd_steps: int = 10,
        per_intersection: bool = True,
        objective: str = "auto",
        seed: int | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(seed=seed, generator=generator)
        check_policy(policy)
        self.policy = policy
        self.scale = check_scale(scale)
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
        if objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {objective!r}; expected one of {OBJECTIVES}")
        if int(queries) < 1 or not 1 <= int(rounds) <= int(queries):
            raise ValueError(f"need queries >= 1 and 1 <= rounds <= queries, got {queries}, {rounds}")
        if int(pgd_steps) < 1:
            raise ValueError(f"pgd_steps must be >= 1, got {pgd_steps}")
        self.queries, self.rounds, self.method = int(queries), int(rounds), method
        self.pgd_steps, self.per_intersection, self.objective = int(pgd_steps), bool(per_intersection), objective

    # ------------------------------------------------------------------ objectives
    def score(self, q0, a0, q, a, q_network: bool) -> torch.Tensor:  # pragma: no cover
        """(m, …, N): how much each candidate serves the attacker (higher is better)."""
        raise NotImplementedError

    def pgd_loss(self, q0, a0, q_raw) -> torch.Tensor:  # pragma: no cover
        """(…, N) differentiable objective the white-box attacker ascends."""
        raise NotImplementedError

    # ------------------------------------------------------------------ queries
    def _query(self, base: TensorDictBase, observation: torch.Tensor):
        """Action values and actions of the policy on candidate observations (m, …)."""
        m = observation.shape[0]
        cand = base.expand(m, *base.batch_size)  # views: no copy of the state per candidate
        cand.set(keys.OBSERVATION, observation)
        out = self.policy(cand)
        return out.get(keys.ACTION_VALUE), out.get(keys.ACTION)

    def _uses_q_network(self, clean: TensorDictBase) -> bool:
        if self.objective == "auto":
            return clean.get(keys.CHOSEN_ACTION_VALUE, None) is not None
        return self.objective == "q_values"

    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        valid = valid_channels(td, observation)
        # What a policy (controller, or defense + controller) reads; nothing else is copied.
        base = td.select(*_POLICY_INPUTS, strict=False)
        with torch.no_grad():
            clean = self.policy(base.clone())
        q0, a0 = finite(clean.get(keys.ACTION_VALUE)), clean.get(keys.ACTION)
        if self.method == "pgd":
            delta = self._pgd(base, observation, valid, q0, a0)
        else:
            delta = self._search(base, observation, valid, q0, a0, self._uses_q_network(clean))
        td.set(keys.OBSERVATION, observation + delta)
        return td

    def _uniform(self, shape, like) -> torch.Tensor:
        return 2.0 * self.draw("uniform", shape, like) - 1.0

    @torch.no_grad()
    def _search(self, base, observation, valid, q0, a0, q_network: bool) -> torch.Tensor:
        # Candidates are vertices of the ball (|delta| = k on every channel), where an
        # l-infinity attack is strongest; each refinement round flips the signs of a random
        # share of the best vertex's channels, half as many as in the round before.
        k = self.scale
        best_delta = best_score = None
        for r, m in enumerate(round_sizes(self.queries, self.rounds)):
            shape = (m, *observation.shape)
            if best_delta is None:
                delta = k * self._random_signs(shape, observation, 0.5)
            else:
                flip = self._random_signs(shape, observation, 0.5 ** (r + 1))
                delta = best_delta * flip
            delta = delta * valid
            q, a = self._query(base, observation + delta)
            score = self.score(q0, a0, finite(q), a, q_network)  # (m, …, N)
            if not self.per_intersection:
                score = score.sum(-1, keepdim=True).expand_as(score)
            top, idx = score.max(dim=0)  # (…, N)
            gather = idx[None, ..., None, None].expand(1, *observation.shape)
            round_best = delta.gather(0, gather).squeeze(0)
            if best_delta is None:
                best_delta, best_score = round_best, top
            else:
                better = (top > best_score)[..., None, None]
                best_delta = torch.where(better, round_best, best_delta)
                best_score = torch.maximum(top, best_score)
        return best_delta

    def _random_signs(self, shape, like, p_negative: float) -> torch.Tensor:
        """-1 with probability ``p_negative``, else +1."""
        return 1.0 - 2.0 * (self.draw("uniform", shape, like) < p_negative).to(like.dtype)

    def _pgd(self, base, observation, valid, q0, a0) -> torch.Tensor:
        from mdrc_rl.transforms.attacks.white_box import differentiable_defense

        # A defense in the queried policy (knows_defense) answers with gradients meanwhile.
        with differentiable_defense(self.policy):
            return self._pgd_steps(base, observation, valid, q0, a0)

    def _pgd_steps(self, base, observation, valid, q0, a0) -> torch.Tensor:
        k = self.scale
        step = 2.5 * k / self.pgd_steps
        delta = (k * self._uniform(observation.shape, observation) * valid).detach()
        for _ in range(self.pgd_steps):
            with torch.enable_grad():  # also inside a no_grad rollout
                delta.requires_grad_(True)
                cand = base.clone()
                cand.set(keys.OBSERVATION, observation + delta)
                q_raw = self.policy(cand).get(keys.ACTION_VALUE)
                loss = self.pgd_loss(q0, a0, q_raw).sum()
                grad = None
                if loss.requires_grad:
                    (grad,) = torch.autograd.grad(loss, delta, allow_unused=True)
            if grad is None:
                raise ValueError(
                    "method='pgd' needs a policy whose action values depend differentiably on "
                    "the observation; use method='query' for this policy"
                )
            delta = ((delta + step * grad.sign()).clamp(-k, k) * valid).detach()
        return delta

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(scale={self.scale}, queries={self.queries}, "
            f"rounds={self.rounds}, method={self.method!r})"
        )



def _policy_label(cfg) -> str:
    label = f"{cfg['name']}_{float(cfg.get('scale'))}"
    if cfg.get("method", "query") != "query":
        label += f"_{cfg['method']}{int(cfg.get('pgd_steps', 10))}"
    else:
        if "queries" in cfg:
            label += f"_q{int(cfg['queries'])}"
        if "rounds" in cfg:
            label += f"r{int(cfg['rounds'])}"
    if not cfg.get("per_intersection", True):
        label += "_joint"
    if cfg.get("knows_defense"):
        label += "_aware"
    return label


@register_attack("mad", PolicyAwareAttackConfig, queries_policy=True, label=_policy_label)
class MADAttack(_PolicyAttack):
    """Maximal action difference within ``|delta| <= scale`` (query access by default).

    Args:
        policy: TensorDictModule writing ``action_value`` and ``action`` (may include a defense).
        scale: Radius k of the l-infinity ball (the paper: 3.5 and 4.0).
        queries: Candidates evaluated per decision (the query budget).
        rounds: Rounds the budget is spent in (1 = one-shot random search).
        method: ``"query"`` (black box) or ``"pgd"`` (white box, gradients).
        pgd_steps: Gradient steps of the white-box variant.
        per_intersection: Choose the best candidate per intersection (else one for all).
        objective: ``"q_values"`` (L2 movement of action values), ``"action"`` (action
            changes first) or ``"auto"`` (Q-values if the policy is a Q-network).
        seed: Seed of the candidate draws.
        generator: A ``torch.Generator`` instead of a seed.
    """

    def score(self, q0, a0, q, a, q_network: bool) -> torch.Tensor:
        distance = (q - q0).norm(dim=-1)
        if q_network:
            return distance
        return (a != a0).to(q.dtype) + 0.5 * distance / (1.0 + distance)

    def pgd_loss(self, q0, a0, q_raw) -> torch.Tensor:
        return ((finite(q_raw) - q0) ** 2).sum(-1)


@register_attack("minq", PolicyAwareAttackConfig, queries_policy=True, label=_policy_label)
class MinQAttack(_PolicyAttack):
    """Make the policy take the action with the lowest clean action value.

    Args: as :class:`MADAttack` (``objective`` is unused: the clean action values decide).
    """

    def score(self, q0, a0, q, a, q_network: bool) -> torch.Tensor:
        return -q0.expand_as(q).gather(-1, a.unsqueeze(-1)).squeeze(-1)

    def pgd_loss(self, q0, a0, q_raw) -> torch.Tensor:
        # The clean value of a softmax-relaxed choice: lower is better for the attacker.
        return -(q_raw.softmax(dim=-1) * q0).sum(-1)
