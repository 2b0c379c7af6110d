"""White-box PGD through the defense and the controller: BPDA through clamps, EOT over randomness.

Threat model (DESIGN.md, "Adaptive attacker"): the attacker knows the controller's weights,
the defense's model and settings, and reads the defense's live history as any direct call
does; it does not know the defense's random draws. Every decision it runs projected
signed-gradient ascent (Madry et al. 2018) on the loss of the controller's clean choice,
differentiating ``defense -> controller``:

- **BPDA** (Athalye et al. 2018): the recovery's clamps (the sampler's x_0 bound, counts
  at 0) pass the gradient as the identity; the recovery's differentiable direct calls do
  this (:class:`~mdrc_rl.transforms.MDRCRecovery`, ``differentiable``), switched on here
  only while the attacker queries (:func:`differentiable_defense`).
- **EOT** (expectation over transformation): with ``eot`` > 1 the candidate is queried on
  ``eot`` draws of the sampler's noise at once (batched) and the losses averaged, so the
  gradient is that of the expected loss. It matters when the defense is random (DDIM with
  eta > 0, RePaint of flagged channels); the draws come from the attacker's generator,
  never from the defense's.

The clean choice ``a0`` is what the controller alone picks on the state the attack
receives. Losses (each ascended): ``margin`` (the best other action's value minus
``a0``'s, as Carlini-Wagner), ``ce`` (cross-entropy of the softmax over action values
against ``a0``) and ``minq`` (as MinQ's white box: minus the clean value of the softmax
choice). Each iterate is scored by whether the pipeline's actual action left ``a0`` (the
share of EOT draws), ties broken by the loss, and the best iterate is kept per intersection
(``per_intersection=False``: one for the whole network). Perturbations stay within
``|delta| <= scale`` on existing channels; the phase, ``valid`` and the clock are never
touched. Without a defense the controller alone is attacked.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from mdrc_rl.controllers.rule_based import MaxPressure
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> env = MockSignalEnv(n_agents=3)
    >>> policy = TensorDictModule(MaxPressure(env.phase_matrix, 0, env.phase_available),
    ...     in_keys=[("agents", "observation")], out_keys=[("agents", "action_value"), ("agents", "action")])
    >>> td = WhiteBoxPGDAttack(policy, scale=4.0, steps=5, seed=0)(env.reset())
    >>> delta = td["agents", "observation"] - td["agents", "observation_clean"]
    >>> bool(delta.abs().max() <= 4.0), bool(delta[0, :3].abs().sum() == 0)
    (True, True)
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import PGD_LOSSES as LOSSES
from mdrc_rl.configs.groups import WhiteBoxPGDConfig
from mdrc_rl.transforms.attacks.base import (
    ObservationAttack,
    check_policy,
    check_scale,
    valid_channels,
)
from mdrc_rl.transforms.attacks.policy_aware import _POLICY_INPUTS, finite
from mdrc_rl.transforms.attacks.registry import register_attack

#: What a queried defense and controller may read (the policy-aware attacks' list).
QUERY_INPUTS = _POLICY_INPUTS


@contextlib.contextmanager
def differentiable_defense(module, generator: torch.Generator | None = None):
    """Within: every recovery inside ``module`` answers direct calls with gradients.

    A recovery is a module with a boolean ``differentiable`` and a ``query_generator``
    attribute (:class:`~mdrc_rl.transforms.MDRCRecovery`); its sampler draws from
    ``generator`` meanwhile. Both are restored on exit. Modules without them (baselines
    that are plain tensor arithmetic) are differentiable as they are.

    Examples:
        >>> from mdrc_rl.transforms import LastValueHold
        >>> with differentiable_defense(LastValueHold()) as found:
        ...     found
        []
    """
    found = [] if module is None else [m for m in module.modules() if _is_recovery(m)]
    saved = [(m.differentiable, m.query_generator) for m in found]
    try:
        for m in found:
            m.differentiable, m.query_generator = True, generator
        yield found
    finally:
        for m, (differentiable, query_generator) in zip(found, saved, strict=True):
            m.differentiable, m.query_generator = differentiable, query_generator


def _is_recovery(module) -> bool:
    return isinstance(getattr(module, "differentiable", None), bool) and hasattr(module, "query_generator")


def project(delta: torch.Tensor, radius, valid: torch.Tensor) -> torch.Tensor:
    """``delta`` clipped to ``|delta| <= radius`` (a number, or a tensor broadcastable to it), 0 off ``valid``.

    Examples:
        >>> project(torch.tensor([[-5.0], [2.0]]), 3.0, torch.tensor([[1.0], [0.0]])).tolist()
        [[-3.0], [0.0]]
    """
    if torch.is_tensor(radius):
        radius = radius.to(delta.dtype)
        return torch.minimum(torch.maximum(delta, -radius), radius) * valid
    return delta.clamp(-radius, radius) * valid


def keep_largest(delta: torch.Tensor, k: int) -> torch.Tensor:
    """``delta`` (…, N, 12, F) with all but its ``k`` largest elements (absolute) per intersection at 0; k = 0: as it is.

    Examples:
        >>> keep_largest(torch.tensor([[[1.0], [-3.0], [2.0]] + [[0.0]] * 9]), 2)[0, :3, 0].tolist()
        [0.0, -3.0, 2.0]
    """
    if not k:
        return delta
    flat = delta.flatten(-2)
    if k >= flat.shape[-1]:
        return delta
    kept = torch.zeros_like(flat, dtype=torch.bool).scatter_(-1, flat.abs().topk(k, dim=-1).indices, True)
    return (flat * kept).reshape(delta.shape)


def signed_gradient_ascent(
    objective: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
    delta: torch.Tensor,
    radius,
    valid: torch.Tensor,
    steps: int,
    step_size: float,
    per_intersection: bool = True,
    sparse: int = 0,
    projection: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """PGD from ``delta``: ``steps`` signed-gradient steps of ``objective``, projected; the best iterate.

    ``objective(delta)`` returns ``(loss, score)``, each (…, N): the loss is ascended, the
    score ranks iterates (higher is better). With ``sparse`` k, every iterate keeps only its k
    largest elements per intersection (:func:`keep_largest`). ``projection`` (a function of the stepped
    perturbation) replaces the ball's clip and ``sparse`` (the detector envelope of
    :class:`~mdrc_rl.transforms.attacks.evasion.EvasionAttack`). Every iterate, the last included, is scored,
    so ``steps`` steps cost ``steps`` forward-backward passes and one more forward pass.

    Raises:
        ValueError: the loss does not depend differentiably on ``delta``.
    """
    best = best_score = None
    for i in range(steps + 1):
        last = i == steps
        with torch.set_grad_enabled(not last):  # also inside a no_grad rollout
            current = delta.detach().requires_grad_(not last)
            loss, score = objective(current)
            grad = None
            if not last and loss.requires_grad:
                (grad,) = torch.autograd.grad(loss.sum(), current, allow_unused=True)
        if not last and grad is None:
            raise ValueError(
                "a white-box attack needs a defense and controller whose outputs depend differentiably on the "
                "observation; use a query attack (mad, minq) for this pipeline"
            )
        score = score.detach()
        if not per_intersection:
            score = score.sum(-1, keepdim=True).expand_as(score)
        if best is None:
            best, best_score = current.detach(), score
        else:
            better = (score > best_score)[..., None, None]
            best, best_score = torch.where(better, current.detach(), best), torch.maximum(score, best_score)
        if not last:
            stepped = current.detach() + step_size * grad.sign()
            delta = keep_largest(project(stepped, radius, valid), sparse) if projection is None else projection(stepped)
    return best


def choice_loss(kind: str, q: torch.Tensor, a0: torch.Tensor, q0: torch.Tensor) -> torch.Tensor:
    """(…, N) loss of the clean choice ``a0`` under action values ``q`` (…, N, P); higher is worse for it.

    Masked phases (value -inf) never count as the other action. ``a0`` (…, N) and ``q0``
    (the clean values, masked ones at 0) broadcast over leading dims of ``q`` (EOT draws).

    Examples:
        >>> q = torch.tensor([[1.0, 3.0, float("-inf")]])
        >>> choice_loss("margin", q, torch.tensor([1]), q).tolist()
        [-2.0]
    """
    a0 = a0.expand(q.shape[:-1])
    chosen = q.gather(-1, a0.unsqueeze(-1)).squeeze(-1)
    if kind == "margin":
        taken = torch.nn.functional.one_hot(a0, q.shape[-1]).bool()
        others = q.masked_fill(taken | ~torch.isfinite(q), float("-inf")).amax(-1)
        margin = others - chosen
        return torch.where(torch.isfinite(margin), margin, torch.zeros_like(margin))
    if kind == "ce":
        return -q.log_softmax(-1).gather(-1, a0.unsqueeze(-1)).squeeze(-1)
    return -(q.softmax(-1) * q0).sum(-1)



def _pgd_label(cfg) -> str:
    label = f"pgd_{float(cfg.get('scale', 4.0))}_s{int(cfg.get('steps', 20))}"
    if int(cfg.get("eot", 1)) > 1:
        label += f"_eot{int(cfg['eot'])}"
    if cfg.get("loss", "margin") != "margin":
        label += f"_{cfg['loss']}"
    if cfg.get("step_size") is not None:
        label += f"_a{float(cfg['step_size']):g}"
    if not cfg.get("random_start", True):
        label += "_zerostart"
    if not cfg.get("per_intersection", True):
        label += "_joint"
    if int(cfg.get("sparse", 0)):
        label += f"_k{int(cfg['sparse'])}"
    return label + ("" if cfg.get("through_defense", True) else "_unaware")


@register_attack("pgd", WhiteBoxPGDConfig, queries_policy=True, given=("defense",), label=_pgd_label)
class WhiteBoxPGDAttack(ObservationAttack):
    """PGD on the controller's clean choice through ``defense -> controller`` (BPDA, EOT).

    Args:
        policy: The controller: a TensorDictModule writing ``action_value`` and ``action``,
            differentiable in the observation (rule-based pressure controllers and the
            learned ones are).
        scale: Radius k of the l-infinity ball (sensor units).
        defense: The defense in front of the controller (a transform called directly:
            :class:`~mdrc_rl.transforms.MDRCDefense`, maybe behind a sanity check), or None
            to attack the controller alone.
        steps: Gradient steps per decision.
        step_size: Size of a signed step (None: 2.5 * scale / steps).
        random_start: Start from a uniform draw inside the ball (else from 0).
        eot: Draws of the defense's sampler noise averaged per step (1: none).
        loss: ``margin``, ``ce`` or ``minq`` (module docstring).
        per_intersection: Keep the best iterate per intersection (else one for all).
        sparse: At most this many elements per intersection perturbed (0: all of them): an
            attack on the blind noise estimate, a median that half the elements unchanged hold.
        seed: Seed of the random start and of the EOT draws.
        generator: A ``torch.Generator`` instead of a seed.
    """

    reads = tuple(dict.fromkeys((*ObservationAttack.reads, *QUERY_INPUTS)))

    def __init__(
        self,
        policy,
        scale: float = 4.0,
        defense=None,
        steps: int = 20,
        step_size: float | None = None,
        random_start: bool = True,
        eot: int = 1,
        loss: str = "margin",
        per_intersection: bool = True,
        sparse: int = 0,
        seed: int | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(seed=seed, generator=generator)
        check_policy(policy)
        if isinstance(sparse, bool) or not isinstance(sparse, int) or sparse < 0:
            raise ValueError(f"sparse must be a whole number of elements >= 0 (0: all), got {sparse!r}")
        self.sparse = sparse
        if loss not in LOSSES:
            raise ValueError(f"unknown loss {loss!r}; expected one of {LOSSES}")
        self.policy, self.defense, self.scale = policy, check_defense(defense), check_scale(scale)
        self.steps, self.eot = check_count("steps", steps), check_count("eot", eot)
        self.step_size = default_step_size(step_size, self.scale, self.steps)
        self.random_start, self.loss, self.per_intersection = bool(random_start), loss, bool(per_intersection)

    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        valid = valid_channels(td, observation)
        base = td.select(*QUERY_INPUTS, strict=False)
        with torch.no_grad():
            clean = self.policy(base.clone())
        a0, q0 = clean.get(keys.ACTION), finite(clean.get(keys.ACTION_VALUE))

        def objective(delta):
            out = query(self.policy, self.defense, base, observation + delta, self.eot, self.generator)
            loss = choice_loss(self.loss, out.get(keys.ACTION_VALUE), a0, q0).mean(0)
            left = (out.get(keys.ACTION) != a0).to(loss.dtype).mean(0)
            tie = loss.detach()
            return loss, left + 0.5 * tie / (1.0 + tie.abs())

        start = keep_largest(start_delta(self, observation, valid, self.scale), self.sparse)
        delta = signed_gradient_ascent(objective, start, self.scale, valid, self.steps, self.step_size,
                                       self.per_intersection, self.sparse)  # fmt: skip
        td.set(keys.OBSERVATION, observation + delta)
        return td

    def __repr__(self) -> str:
        defense = "none" if self.defense is None else type(self.defense).__name__
        sparse = f", sparse={self.sparse}" if self.sparse else ""
        return (f"WhiteBoxPGDAttack(scale={self.scale}, steps={self.steps}, eot={self.eot}, loss={self.loss!r}{sparse}, "
                f"defense={defense})")  # fmt: skip


def query(policy, defense, base: TensorDictBase, observation: torch.Tensor, eot: int, generator) -> TensorDictBase:
    """``policy(defense(state))`` on ``observation``, repeated over a leading dim of ``eot`` draws.

    The defense answers with gradients (:func:`differentiable_defense`), its sampler drawing
    from ``generator``; ``policy`` None returns what the defense passes on.
    """
    cand = base.expand(eot, *base.batch_size)  # views: no copy of the state per draw
    cand.set(keys.OBSERVATION, observation.expand(eot, *observation.shape))
    if defense is not None:
        with differentiable_defense(defense, generator):
            cand = defense(cand)
    return cand if policy is None else policy(cand)


def start_delta(attack: ObservationAttack, observation: torch.Tensor, valid: torch.Tensor, radius) -> torch.Tensor:
    """A uniform draw in the ball (the attack's generator), or 0 when the attack starts from 0."""
    if not attack.random_start:
        return torch.zeros_like(observation)
    return project(radius * (2.0 * attack.draw("uniform", observation.shape, observation) - 1.0), radius, valid)


def check_defense(defense):
    """A defense to query: a callable transform, or None."""
    if defense is not None and not callable(defense):
        raise TypeError(f"defense must be a callable transform or None, got {type(defense).__name__}")
    return defense


def check_count(name: str, value) -> int:
    """A positive integer option (steps, draws, decisions)."""
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def default_step_size(step_size, scale: float, steps: int) -> float:
    """The PGD step size: given, or 2.5 * scale / steps (Madry et al.: the ball crossed in steps / 2.5)."""
    if step_size is None:
        return 2.5 * scale / steps
    if not float(step_size) > 0 or float(step_size) == float("inf"):
        raise ValueError(f"step_size must be a finite number > 0 or None, got {step_size}")
    return float(step_size)
