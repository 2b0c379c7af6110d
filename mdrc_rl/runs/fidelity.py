"""Fidelity that predicts control: how a recovered state differs from the clean one where a controller looks.

MAE, RMSE and PSNR (:class:`mdrc_rl.runs.episode.Fidelity`) say how large an error is, not
which way it points nor whether a decision changes. Zero-mean noise averages out when phase
pressures are compared; a recovery shrunk towards a source city's typical state shifts every
phase the same wrong way. The metrics here are pure functions of the clean state, the
recovered one, the valid mask and the phase layout:

- :func:`channel_bias`: mean (recovered - clean) per movement channel and feature.
- :func:`phase_pressure_bias`: the same of each phase's pressure, summed over its channels
  by :func:`~mdrc_rl.controllers.rule_based.phase_scores`, what MaxPressure and
  Advanced-MaxPressure compare.
- :func:`pressure_order_agreement`: of the pairs of available phases the clean state
  orders strictly, the share the recovered state orders the same way (a Kendall-type
  concordance; tau = 2 share - 1 when the recovered state has no ties).
- :func:`decision_agreement`: the share of intersection-decisions where a controller decides
  on the recovered state as on the clean one.

:class:`ControlFidelity` sums them over an episode (closed loop or a replay), per role
(``observed``: what the controller saw; ``received``: what the sensors delivered).

Examples:
    >>> import torch
    >>> from mdrc_rl.layout import PHASES_4
    >>> from mdrc_rl.phases import phase_matrix
    >>> clean = torch.zeros(1, 12, 1); clean[0, 7, 0] = 5.0       # north straight queue
    >>> recovered = clean.clone(); recovered[0, 1, 0] = 6.0        # a west straight queue made up
    >>> valid = torch.ones(1, 12, dtype=torch.bool)
    >>> channel_bias(clean, recovered, valid)[1].tolist()
    [6.0]
    >>> phase_pressure_bias(clean, recovered, phase_matrix(PHASES_4), pressure_index=0).tolist()
    [6.0, 0.0, 0.0, 0.0]
    >>> from mdrc_rl.controllers.rule_based import MaxPressure
    >>> mp = MaxPressure(phase_matrix(PHASES_4), pressure_index=0)
    >>> decision_agreement(mp(clean)[1], mp(recovered)[1])
    0.0
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import torch
from tensordict.nn import TensorDictModule

from mdrc_rl import keys
from mdrc_rl.controllers.rule_based import AdvancedMaxPressure, MaxPressure, phase_scores

#: A decider: the action (..., N) a controller takes on ``td`` with ``observation`` in place of its own.
Decider = Callable[[object, torch.Tensor], torch.Tensor]
#: The roles a fidelity is measured for: what the controller saw, and what the sensors delivered.
ROLES = ("observed", "received")


def _expanded_valid(valid: torch.Tensor, clean: torch.Tensor) -> torch.Tensor:
    """``valid`` (N, 12) or (..., N, 12) as a bool mask of ``clean``'s shape without its feature dim."""
    valid = valid.bool()
    if valid.shape[-2:] != clean.shape[-3:-1]:
        raise ValueError(f"valid of shape {tuple(valid.shape)} does not cover states of shape {tuple(clean.shape)}; "
                         "expected (..., N, 12) matching the states' (..., N, 12, F)")  # fmt: skip
    return valid.expand(clean.shape[:-1])


def _check_same(clean: torch.Tensor, recovered: torch.Tensor) -> None:
    if clean.shape != recovered.shape or clean.dim() < 3:
        raise ValueError(f"clean {tuple(clean.shape)} and recovered {tuple(recovered.shape)}: expected the same "
                         "shape (..., N, 12, F)")  # fmt: skip


def channel_bias_sums(clean: torch.Tensor, recovered: torch.Tensor, valid: torch.Tensor):
    """Summed signed error (12, F) over the valid entries of every leading dim, and the count per channel (12,)."""
    _check_same(clean, recovered)
    mask = _expanded_valid(valid, clean)
    err = torch.where(mask.unsqueeze(-1), recovered - clean, torch.zeros((), dtype=clean.dtype))
    lead = tuple(range(err.dim() - 2))
    return err.sum(lead).double(), mask.sum(tuple(range(mask.dim() - 1))).double()


def channel_bias(clean: torch.Tensor, recovered: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean signed error (recovered - clean) per movement channel and feature, over existing channels.

    Args:
        clean: True sensor values (..., N, 12, F).
        recovered: What the controller saw, same shape.
        valid: Existing channels, (N, 12) or (..., N, 12); the others are left out.

    Returns:
        (12, F) float64; NaN on a channel that exists at no intersection.

    Raises:
        ValueError: the shapes do not agree.

    Examples:
        >>> clean = torch.zeros(2, 12, 1); recovered = clean + 1.0
        >>> valid = torch.ones(2, 12, dtype=torch.bool); valid[0, 0] = False; recovered[0, 0] = 100.0
        >>> channel_bias(clean, recovered, valid)[:2, 0].tolist()   # channel 0 counts intersection 1 only
        [1.0, 1.0]
    """
    sums, counts = channel_bias_sums(clean, recovered, valid)
    return sums / counts.unsqueeze(-1)  # 0 / 0 = NaN where a channel never exists


def phase_pressures(observation: torch.Tensor, matrix: torch.Tensor, pressure_index: int) -> torch.Tensor:
    """Each phase's pressure (..., N, P) as the pressure controllers compute it from the channels."""
    return phase_scores(observation[..., pressure_index], matrix.to(observation.dtype))


def _available(available: torch.Tensor | None, scores: torch.Tensor) -> torch.Tensor:
    if available is None:
        return torch.ones(scores.shape, dtype=torch.bool)
    return available.bool().expand(scores.shape)


def phase_pressure_bias_sums(clean, recovered, matrix, pressure_index: int, available=None):
    """Summed signed phase-pressure error (P,) over available (intersection, phase) and the counts (P,)."""
    _check_same(clean, recovered)
    err = phase_pressures(recovered, matrix, pressure_index) - phase_pressures(clean, matrix, pressure_index)
    mask = _available(available, err)
    err = torch.where(mask, err, torch.zeros((), dtype=err.dtype))
    lead = tuple(range(err.dim() - 1))
    return err.sum(lead).double(), mask.sum(lead).double()


def phase_pressure_bias(clean, recovered, matrix, pressure_index: int, available=None) -> torch.Tensor:
    """Mean signed error of each phase's pressure, over the intersections where it is available.

    Invalid channels are zero-padded in every state, so they add nothing to a phase's pressure.

    Args:
        clean: True sensor values (..., N, 12, F).
        recovered: What the controller saw, same shape.
        matrix: (P, 12) phase matrix (:func:`mdrc_rl.phases.phase_matrix`).
        pressure_index: Position of the pressure feature the controller compares.
        available: Optional (N, P) phases available per intersection
            (:func:`mdrc_rl.phases.phase_availability`).

    Returns:
        (P,) float64; NaN for a phase available nowhere.

    Examples:
        >>> from mdrc_rl.layout import PHASES_4
        >>> from mdrc_rl.phases import phase_matrix
        >>> clean = torch.zeros(1, 12, 1); recovered = clean - 0.5    # every channel shrunk by 0.5
        >>> phase_pressure_bias(clean, recovered, phase_matrix(PHASES_4), 0).tolist()   # two channels a phase
        [-1.0, -1.0, -1.0, -1.0]
    """
    sums, counts = phase_pressure_bias_sums(clean, recovered, matrix, pressure_index, available)
    return sums / counts


def pressure_order_counts(clean_scores: torch.Tensor, recovered_scores: torch.Tensor, available=None) -> tuple[int, int]:
    """(pairs ordered the same, pairs) over the pairs of available phases the clean scores order strictly."""
    mask = _available(available, clean_scores)
    pair = mask.unsqueeze(-1) & mask.unsqueeze(-2)
    pair = torch.triu(pair, diagonal=1)
    clean_sign = torch.sign(clean_scores.unsqueeze(-1) - clean_scores.unsqueeze(-2))
    recovered_sign = torch.sign(recovered_scores.unsqueeze(-1) - recovered_scores.unsqueeze(-2))
    strict = pair & (clean_sign != 0)
    return int((strict & (clean_sign == recovered_sign)).sum()), int(strict.sum())


def pressure_order_agreement(clean_scores: torch.Tensor, recovered_scores: torch.Tensor, available=None) -> float:
    """Share of phase pairs the clean scores order strictly that the recovered scores order the same way.

    Ties of the clean state (two empty phases) say nothing about order and are left out; a
    pair the recovered state ties while the clean one does not counts as disagreement.

    Args:
        clean_scores: Phase pressures of the clean state (..., N, P) (:func:`phase_pressures`).
        recovered_scores: The same of the recovered state.
        available: Optional (N, P) phases available per intersection.

    Returns:
        A share in [0, 1]; NaN when the clean state orders no pair.

    Examples:
        >>> pressure_order_agreement(torch.tensor([[3.0, 2.0, 1.0, 0.0]]), torch.tensor([[3.0, 2.0, 0.0, 1.0]]))
        0.8333333333333334
    """
    same, pairs = pressure_order_counts(clean_scores, recovered_scores, available)
    return same / pairs if pairs else math.nan


def decision_agreement(clean_actions: torch.Tensor, recovered_actions: torch.Tensor) -> float:
    """Share of intersection-decisions where the action on the recovered state is the action on the clean one.

    Examples:
        >>> decision_agreement(torch.tensor([0, 1, 2, 3]), torch.tensor([0, 1, 2, 0]))
        0.75
    """
    if clean_actions.shape != recovered_actions.shape:
        raise ValueError(f"actions of shapes {tuple(clean_actions.shape)} and {tuple(recovered_actions.shape)}: "
                         "expected the same shape")  # fmt: skip
    return float((clean_actions == recovered_actions).double().mean()) if clean_actions.numel() else math.nan


def action_on(policy, td, observation: torch.Tensor) -> torch.Tensor:
    """The policy's action on ``td`` with ``observation`` in place of its own; ``td`` is untouched.

    A plain ``TensorDictModule`` (the rule-based controllers) is asked through its module
    directly, the very computation it makes on ``td``, without the TensorDict round trip.
    """
    if type(policy) is TensorDictModule and not getattr(policy, "_kwargs", None) and keys.ACTION in policy.out_keys:
        inputs = [observation if key == keys.OBSERVATION else td.get(key) for key in policy.in_keys]
        out = policy.module(*inputs)
        return out[policy.out_keys.index(keys.ACTION)] if len(policy.out_keys) > 1 else out
    probe = td.clone(False)  # new containers, the same tensors: the original is untouched
    probe.set(keys.OBSERVATION, observation)
    return policy(probe).get(keys.ACTION)


def same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Whether two tensors hold the same bytes (unlike ``==``, -0.0 is not 0.0).

    Equal values are compared first (cheap, and false for nearly every recovered state), so
    a NaN anywhere answers False: then the controller is asked, which is never wrong.

    Examples:
        >>> same_bits(torch.tensor([0.0, 1.5]), torch.tensor([0.0, 1.5]))
        True
        >>> same_bits(torch.tensor([0.0]), torch.tensor([-0.0]))
        False
    """
    if a is b:
        return True
    if a.shape != b.shape or a.dtype != b.dtype or not torch.equal(a, b):
        return False
    return torch.equal(a.contiguous().view(torch.uint8), b.contiguous().view(torch.uint8))


def policy_decider(policy) -> Decider:
    """A controller's ``TensorDictModule`` (rule-based or learned) as a :data:`Decider`."""
    return lambda td, observation: action_on(policy, td, observation)


def rule_based_deciders(matrix: torch.Tensor, available: torch.Tensor | None, features: Sequence[str]) -> dict[str, Decider]:
    """The pressure controllers that the observed features allow, as deciders.

    ``advanced_max_pressure`` (features ``pressure`` and ``running``), ``max_pressure``
    (``raw_pressure``, the project's MaxPressure) and ``pressure_top1`` (MaxPressure on the
    efficient ``pressure``: the phase the pressure ranking puts first).

    Examples:
        >>> from mdrc_rl.layout import PHASES_4
        >>> from mdrc_rl.phases import phase_matrix
        >>> sorted(rule_based_deciders(phase_matrix(PHASES_4), None, ("pressure", "running")))
        ['advanced_max_pressure', 'pressure_top1']
    """
    features = list(features)
    out_keys = [keys.ACTION_VALUE, keys.ACTION]
    modules = {}
    if "pressure" in features and "running" in features:
        amp = AdvancedMaxPressure(matrix, features.index("pressure"), features.index("running"), phase_available=available)
        modules["advanced_max_pressure"] = TensorDictModule(amp, in_keys=[keys.OBSERVATION, keys.PHASE], out_keys=out_keys)
    if "raw_pressure" in features:
        mp = MaxPressure(matrix, features.index("raw_pressure"), phase_available=available)
        modules["max_pressure"] = TensorDictModule(mp, in_keys=[keys.OBSERVATION], out_keys=out_keys)
    if "pressure" in features:
        top1 = MaxPressure(matrix, features.index("pressure"), phase_available=available)
        modules["pressure_top1"] = TensorDictModule(top1, in_keys=[keys.OBSERVATION], out_keys=out_keys)
    return {name: policy_decider(module) for name, module in modules.items()}


def moment_sums(clean: torch.Tensor, value: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per feature (F, 6): count, sum of clean, of value, of clean^2, of value^2 and of value x clean over existing channels.

    Summed over decisions, they give :func:`gain_and_spread`.
    """
    _check_same(clean, value)
    mask = _expanded_valid(valid, clean).unsqueeze(-1).expand_as(clean).to(clean.dtype)
    c, v = (clean * mask).flatten(0, -2), (value * mask).flatten(0, -2)
    return torch.stack([mask.flatten(0, -2).sum(0), c.sum(0), v.sum(0), (c * c).sum(0), (v * v).sum(0), (v * c).sum(0)], dim=-1)


def gain_and_spread(sums: torch.Tensor) -> tuple[list[float | None], list[float | None]]:
    """Per feature, the gain cov(value, clean) / var(clean) and the spread std(value) / std(clean).

    The gain is how much of a change of the true state reaches what the controller reads (1: all
    of it; a recovery that shrinks towards its training data's typical state has gain < 1); the
    spread above the gain is noise passed on. None where the clean feature does not vary.

    Examples:
        >>> clean = torch.arange(12.0).view(1, 12, 1)
        >>> gain, spread = gain_and_spread(moment_sums(clean, 0.5 * clean + 3.0, torch.ones(1, 12, dtype=torch.bool)))
        >>> round(gain[0], 3), round(spread[0], 3)
        (0.5, 0.5)
    """
    gains, spreads = [], []
    for n, sc, sv, scc, svv, svc in sums.double().tolist():
        var_c = scc / n - (sc / n) ** 2 if n else 0.0
        if var_c <= 1e-12:
            gains.append(None), spreads.append(None)
            continue
        cov = svc / n - (sc / n) * (sv / n)
        var_v = max(svv / n - (sv / n) ** 2, 0.0)
        gains.append(cov / var_c)
        spreads.append(math.sqrt(var_v / var_c))
    return gains, spreads


def _mean_or_none(total: float, count: float) -> float | None:
    return total / count if count else None


class ControlFidelity:
    """Sums, over an episode, the bias, pressure-order and decision-agreement metrics of each role.

    Args:
        matrix: (P, 12) phase matrix of the controller's action space.
        available: Optional (N, P) phases available per intersection.
        features: The observation's feature names (the last dim of the states).
        deciders: Controller name -> :data:`Decider` whose agreement is measured
            (:func:`rule_based_deciders`, :func:`policy_decider`).

    Examples:
        >>> from tensordict import TensorDict
        >>> from mdrc_rl.layout import PHASES_4
        >>> from mdrc_rl.phases import phase_matrix
        >>> matrix = phase_matrix(PHASES_4)
        >>> control = ControlFidelity(matrix, None, ("pressure",), rule_based_deciders(matrix, None, ("pressure",)))
        >>> clean = torch.zeros(1, 12, 1); clean[0, 7] = 5.0
        >>> td = TensorDict({"agents": TensorDict({"observation": clean, "valid": torch.ones(1, 12, dtype=torch.bool),
        ...                  "phase": torch.eye(8)[:1]}, batch_size=(1,))}, batch_size=())
        >>> control.update(td, clean, {"observed": clean + 0.25, "received": clean})
        >>> s = control.summary()
        >>> s["observed_channel_bias_abs"], s["observed_pressure_bias_abs"], s["observed_agreement"]
        (0.25, 0.5, {'pressure_top1': 1.0})
    """

    def __init__(self, matrix: torch.Tensor, available, features: Sequence[str], deciders: Mapping[str, Decider]):
        self.matrix = matrix.float()
        self.available = None if available is None else available.bool()
        self.features = tuple(features)
        self.deciders = dict(deciders)
        self.pressure_index = self.features.index("pressure") if "pressure" in self.features else None
        if self.pressure_index is None and "raw_pressure" in self.features:
            self.pressure_index = self.features.index("raw_pressure")
        n_channels, n_features, n_phases = self.matrix.shape[1], len(self.features), self.matrix.shape[0]
        self.channel_sum = {r: torch.zeros(n_channels, n_features, dtype=torch.float64) for r in ROLES}
        self.channel_count = torch.zeros(n_channels, dtype=torch.float64)
        self.pressure_sum = {r: torch.zeros(n_phases, dtype=torch.float64) for r in ROLES}
        self.pressure_count = torch.zeros(n_phases, dtype=torch.float64)
        self.order = {r: [0, 0] for r in ROLES}
        self.agree = {r: dict.fromkeys(self.deciders, 0) for r in ROLES}
        self.decisions = 0

    def update(self, td, clean: torch.Tensor, states: Mapping[str, torch.Tensor]) -> None:
        """Add one decision: ``td`` (for the phase and any other controller input), the clean state, each role's state."""
        valid = td.get(keys.VALID)
        counted = False
        clean_scores = None if self.pressure_index is None else phase_pressures(clean, self.matrix, self.pressure_index)
        clean_actions = {name: decide(td, clean) for name, decide in self.deciders.items()}
        for role, state in states.items():
            sums, counts = channel_bias_sums(clean, state, valid)
            self.channel_sum[role] += sums
            if clean_scores is not None:
                p_sums, p_counts = phase_pressure_bias_sums(clean, state, self.matrix, self.pressure_index, self.available)
                self.pressure_sum[role] += p_sums
                scores = phase_pressures(state, self.matrix, self.pressure_index)
                same, pairs = pressure_order_counts(clean_scores, scores, self.available)
                self.order[role][0] += same
                self.order[role][1] += pairs
            for name, decide in self.deciders.items():
                actions = clean_actions[name] if same_bits(state, clean) else decide(td, state)
                self.agree[role][name] += int((actions == clean_actions[name]).sum())
            if not counted:
                self.channel_count += counts
                if clean_scores is not None:
                    self.pressure_count += p_counts
                self.decisions += int(next(iter(clean_actions.values())).numel()) if clean_actions else 0
                counted = True

    def summary(self) -> dict:
        """Per role: ``channel_bias`` (12 x F, null where no channel), ``channel_bias_abs`` (its mean |.|),
        ``pressure_bias`` (per phase, null where unavailable), ``pressure_bias_abs``, ``pressure_order``
        (share) and ``agreement`` (controller -> share); those that were not measured are left out."""
        out: dict = {}
        seen = self.channel_count > 0
        for role in ROLES:
            if not bool(seen.any()):
                break
            bias = self.channel_sum[role] / self.channel_count.clamp_min(1).unsqueeze(-1)
            out[f"{role}_channel_bias"] = [[float(v) for v in row] if ok else None for row, ok in zip(bias, seen.tolist(), strict=True)]
            out[f"{role}_channel_bias_abs"] = float(bias[seen].abs().mean())
            phase_seen = self.pressure_count > 0
            if self.pressure_index is not None and bool(phase_seen.any()):
                p_bias = self.pressure_sum[role] / self.pressure_count.clamp_min(1)
                out[f"{role}_pressure_bias"] = [float(v) if ok else None for v, ok in zip(p_bias, phase_seen.tolist(), strict=True)]
                out[f"{role}_pressure_bias_abs"] = float(p_bias[phase_seen].abs().mean())
                same, pairs = self.order[role]
                if pairs:
                    out[f"{role}_pressure_order"] = same / pairs
            if self.decisions:
                out[f"{role}_agreement"] = {name: n / self.decisions for name, n in self.agree[role].items()}
        return out
