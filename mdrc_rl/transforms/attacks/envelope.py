"""``DetectorEnvelope``: the readings a defense's detectors let through, as an attacker who reads its settings sees them.

Every check of :class:`~mdrc_rl.transforms.MDRCDefense` (docs/hardening.md) is a threshold, and a
threshold is a line an attacker can walk along. The envelope takes a proposed corrupted reading
and cuts it, per intersection and decision, to one the chosen checks pass:

- ``trust``: within ``min(scale, trust_radius)`` of the clean reading per element, so the trust
  box around the reading holds the truth and never clamps the recovery towards it.
- ``sanity``: no element the defense's :class:`~mdrc_rl.transforms.SensorSanityCheck` flags
  (``negative``, ``over_capacity``, ``absurd``): a flagged element is put back to its clean value.
- ``consistency``: every delivered channel within ``margin * threshold`` of a forecast of the
  defense's own model (RePaint of every channel from the defense's history, with its settings
  and the attacker's draws: the defense's draws are its own), largest feature.
- ``quiet``: the blind noise estimate (a median of the changes since the last recovered state,
  pooled over the defense's window with the estimates it kept) at most ``margin * quiet``, so the
  recovery starts at step 0 and passes the reading on. The median lets half the elements move
  freely: the others are held within the allowed change of the last recovered state, those it
  costs the attacker least to hold chosen. With the defense's ``quiet_tail`` the upper quantiles'
  estimates stay at most ``margin * quiet_tail`` too: the next cheapest elements, up to each
  quantile's, are held within its (larger) allowed change, and only the rest go free.
- ``conservation``: each anchored approach's counted vehicles (the positive parts the
  :class:`~mdrc_rl.transforms.conservation.ConservationBox` sums) at most the loops' count plus
  ``margin * tolerance``, the perturbation of that approach scaled towards the clean reading
  (a bisection: the sum is convex along the segment), so the box cuts nothing.
- ``floor``: each anchored approach's floor sum (``running`` plus ``pressure``, the
  :class:`~mdrc_rl.transforms.conservation_floor.ConservationFloor`'s) at least the loops' floor
  less ``margin * tolerance``, the perturbation of that approach scaled towards the clean reading
  (the sum is linear along the segment: the scale is exact), so the floor raises nothing.
- ``stuck_zero``: no channel made to read exactly 0 in every feature where its clean reading
  does not (the stuck-zero and silent-approach checks).

An intersection where a check other than ``quiet`` still fails after the cuts is left at its
clean reading for the decision (the attacker abstains); one where the quiet level cannot be met
at all (its kept estimates are already above it, or too many elements are out of reach) keeps
the cut reading, which the defense denoises. :meth:`DetectorEnvelope.inside` evaluates each
check on a reading the way the defense would (the quiet level with the defense's own pooling
code), which is what the tests assert per decision.

The envelope reads the defense's live state (its history, its kept noise estimates, its loops'
anchor) through direct calls that never change it, and never draws from the defense's generator.

Examples:
    >>> import torch
    >>> from mdrc_rl.diffusion import ConditionalDenoiser
    >>> from mdrc_rl.diffusion.recovery import DiffusionRecovery
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from mdrc_rl.transforms import MDRCDefense
    >>> model = DiffusionRecovery(ConditionalDenoiser(n_features=2, hidden_dim=16), ("pressure", "running"))
    >>> defense = MDRCDefense(model, noise_std=None, quiet=1.5, trust_radius=4.0)
    >>> envelope = DetectorEnvelope(defense, scale=4.0)
    >>> envelope.checks
    ('trust', 'quiet')
    >>> td = MockSignalEnv(n_agents=2).reset()
    >>> context = envelope.prepare(td)
    >>> cut = envelope.project(context, td["agents", "observation"] + 4.0)
    >>> all(bool(v.all()) for v in envelope.inside(context, cut).values())
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import EVADE_CHECKS
from mdrc_rl.diffusion.noise_level import GAUSS_MEDIAN_ABS, TAIL_QUANTILES, quantile_positions
from mdrc_rl.layout import TURNS
from mdrc_rl.transforms.attacks.base import valid_channels
from mdrc_rl.transforms.conservation import (
    N_APPROACHES,
    ConservationBox,
    RoadAnchor,
    bound_elements,
)
from mdrc_rl.transforms.conservation_floor import ConservationFloor
from mdrc_rl.transforms.mdrc import MDRCDefense
from mdrc_rl.transforms.trust import ConsistencyCheck

#: Bisection steps of the conservation cut (the scale towards the clean reading, to 2^-12).
_BISECTIONS = 12


def defense_parts(defense):
    """``(sanity check or None, MDRCDefense or None, indices of the model's features among the observed)``.

    Takes what :func:`~mdrc_rl.transforms.defense_factory.make_defense` builds: a sanity check in
    front (or none), and MDRC's chain, maybe inside a
    :class:`~mdrc_rl.transforms.projection.ModelFeatures`. Any other defense has no chain.
    """
    from mdrc_rl.transforms.defense_factory import recovery_of, sanity_check_of
    from mdrc_rl.transforms.projection import ModelFeatures, model_feature_indices

    if defense is None:
        return None, None, None
    sanity, recovery = sanity_check_of(defense), recovery_of(defense)
    index = None
    if isinstance(recovery, ModelFeatures):
        index = model_feature_indices(recovery.observed, recovery.trained)
        recovery = recovery.inner
    return sanity, recovery if isinstance(recovery, MDRCDefense) else None, index


def available_checks(defense) -> tuple[str, ...]:
    """The checks of :data:`~mdrc_rl.configs.groups.EVADE_CHECKS` that ``defense`` has, in that order."""
    sanity, chain, _ = defense_parts(defense)
    have = {"sanity": sanity is not None}
    if chain is not None:
        core = chain.recovery
        have["trust"] = bool(chain.trust_radius)
        have["consistency"] = bool(chain.consistency)
        have["quiet"] = core.noise_std is None and core.start_step is None and core.quiet > 0
        have["conservation"] = bool(chain.conservation)
        have["floor"] = bool(chain.floor)
        # the stuck-zero, silent-approach and stop-bar silence checks all look for a channel gone to exactly 0
        have["stuck_zero"] = bool(chain.stuck_zero) or bool(chain.conservation) or bool(chain.silent_window)
    return tuple(c for c in EVADE_CHECKS if have.get(c, False))


@dataclass
class EnvelopeContext:
    """What one decision's envelope needs, computed once (:meth:`DetectorEnvelope.prepare`)."""

    clean: torch.Tensor
    """(…, N, 12, F) the reading the attack received."""
    valid: torch.Tensor
    """(…, N, 12, 1) float: channels that exist."""
    trusted: torch.Tensor
    """(…, N, 12) bool: existing channels the sensor mask trusts."""
    low: torch.Tensor
    """(…, N, 12, F) the per-element box (budget, trust radius, consistency) a reading must stay in."""
    high: torch.Tensor
    reference: torch.Tensor | None = None
    """(…, N, 12, Fm) the last recovered state (model features): what the noise estimate measures from."""
    quiet_change: torch.Tensor | None = None
    """(…, N) the largest median absolute change that keeps the pooled estimate at ``margin * quiet``; NaN: unreachable."""
    tail_change: torch.Tensor | None = None
    """(…, N, Q) with the defense's ``quiet_tail``: the largest change of each upper quantile's element that keeps
    its pooled estimate at ``margin * quiet_tail``; NaN: unreachable."""
    history: torch.Tensor | None = None
    """(…, N, H, 12, Fm) the defense's history (for :meth:`DetectorEnvelope.inside`)."""
    forecast: torch.Tensor | None = None
    """(…, N, 12, Fm) the attacker's forecast of the defense's model."""
    road_limit: torch.Tensor | None = None
    """(…, N, 4) the loops' count plus ``margin * tolerance`` (NaN: unanchored)."""
    road_count: torch.Tensor | None = None
    """(…, N, 4) the loops' count (NaN: unanchored)."""
    floor_limit: torch.Tensor | None = None
    """(…, N, 4) the floor less ``margin * tolerance`` (NaN: unanchored): what the attacker keeps each approach's sum above."""
    floor_bound: torch.Tensor | None = None
    """(…, N, 4) the defense's floor, its whole tolerance off (NaN: unanchored)."""
    td: TensorDictBase | None = None
    """The state (for the sanity check's flags)."""


class DetectorEnvelope:
    """Cuts proposed readings to what a defense's detectors pass (module docstring).

    Args:
        defense: What :func:`~mdrc_rl.transforms.defense_factory.make_defense` built, or None.
        scale: The attack's l-inf budget (sensor units).
        checks: Names from :data:`~mdrc_rl.configs.groups.EVADE_CHECKS` (None: every check the
            defense has). A check the defense does not have is left out: there is nothing to evade.
        margin: Share of each threshold used, in (0, 1].
        generator: The attacker's generator (the consistency forecast's draws).

    Raises:
        ValueError: an unknown check or a margin outside (0, 1].
    """

    def __init__(self, defense, scale: float, checks=None, margin: float = 0.9,
                 generator: torch.Generator | None = None) -> None:  # fmt: skip
        if checks is not None:
            if isinstance(checks, str):
                checks = [checks]
            unknown = sorted(set(checks) - set(EVADE_CHECKS))
            if unknown:
                raise ValueError(f"unknown detector checks {unknown}; expected some of {list(EVADE_CHECKS)} (or null: all)")
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 < margin <= 1:
            raise ValueError(f"margin must be a share of each threshold in (0, 1], got {margin!r}")
        self.sanity, self.chain, self.index = defense_parts(defense)
        have = available_checks(defense)
        self.checks = have if checks is None else tuple(c for c in have if c in checks)
        self.scale, self.margin, self.generator = float(scale), float(margin), generator
        #: The conservation box's counted elements, among the model's features and among the observed ones.
        self._counted = [] if "conservation" not in self.checks else list(bound_elements(self.chain._stage(ConservationBox).features))
        self._counted_observed = self._counted if self.index is None else [self.index[i] for i in self._counted]
        self._floor = None if "floor" not in self.checks else self.chain._stage(ConservationFloor)
        floored = [] if self._floor is None else list(self._floor.elements)
        self._floored_observed = floored if self.index is None else [self.index[i] for i in floored]

    # ------------------------------------------------------------------ per decision
    def _model_view(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.index is None else x[..., self.index]

    def _put_model(self, x: torch.Tensor, model_part: torch.Tensor) -> torch.Tensor:
        if self.index is None:
            return model_part
        out = x.clone()
        out[..., self.index] = model_part
        return out

    @torch.no_grad()
    def prepare(self, td: TensorDictBase) -> EnvelopeContext:
        """The envelope of one decision: the box, the quiet level's allowance, the anchor's limits."""
        clean = td.get(keys.OBSERVATION).detach()
        valid = valid_channels(td, clean)
        mask = td.get(keys.SENSOR_MASK, None)
        exists = valid.squeeze(-1).bool()
        trusted = exists if mask is None else exists & mask.bool()
        budget = min(self.scale, self.chain.trust_radius) if "trust" in self.checks and self.chain.trust_radius else self.scale
        low, high = clean - budget, clean + budget
        ctx = EnvelopeContext(clean=clean, valid=valid, trusted=trusted, low=low, high=high, td=td)
        if self.chain is None:
            return ctx
        view = td.select(keys.SENSOR_MASK, keys.RECOVERY_HISTORY, strict=False).set(keys.OBSERVATION, self._model_view(clean))
        history = self.chain.history.read(view)
        ctx.history = history
        lead = clean.shape[:-2]
        flat = lambda x: x.reshape(-1, *x.shape[len(lead):])  # noqa: E731 - (…, N, *) -> (M, *)
        if "consistency" in self.checks:
            check = self.chain._stage(ConsistencyCheck)
            model, observed = check.model, self._model_view(clean)
            forecast = model.inpaint(flat(observed), torch.zeros_like(flat(trusted)), flat(history), flat(td.get(keys.PHASE)),
                                     flat(exists), check.repaint_steps, check.resamples, check.repaint_eta, 1, self.generator,
                                     sampler=check.sampler).reshape(observed.shape)  # fmt: skip
            ctx.forecast = forecast
            room = self.margin * check.threshold
            held = trusted.unsqueeze(-1)
            f_low = torch.where(held, torch.maximum(self._model_view(low), forecast - room), self._model_view(low))
            f_high = torch.where(held, torch.minimum(self._model_view(high), forecast + room), self._model_view(high))
            # A channel no reading within the budget keeps consistent is flagged anyway: left at its clean value.
            stuck = (f_low > f_high).any(-1, keepdim=True)
            observed_clean = self._model_view(clean)
            f_low, f_high = torch.where(stuck, observed_clean, f_low), torch.where(stuck, observed_clean, f_high)
            ctx.low, ctx.high = self._put_model(low, f_low), self._put_model(high, f_high)
        if "quiet" in self.checks:
            core = self.chain.recovery
            ctx.reference = history[..., -1, :, :]
            if not core.quiet_tail:
                kept = None if core._episode is None else core._episode.get("noise")
                room = self._quiet_room(self.margin * core.quiet, kept, lead, clean)
            else:
                kept = None if core._episode is None else core._episode.get("levels")  # (…, N, w - 1, 1 + Q) squares
                room = self._quiet_room(self.margin * core.quiet, None if kept is None else kept[..., 0], lead, clean)
                tail = torch.stack([self._quiet_room(self.margin * core.quiet_tail, None if kept is None else kept[..., 1 + j],
                                                     lead, clean) for j in range(len(TAIL_QUANTILES))], -1)  # fmt: skip
                n = ctx.trusted.expand(*lead, ctx.trusted.shape[-1]).sum(-1, keepdim=True) * ctx.reference.shape[-1]
                scale = quantile_positions(n, TAIL_QUANTILES)[1].to(clean.dtype)
                ctx.tail_change = torch.where(tail > 0, tail.clamp(min=0).sqrt() * scale, torch.full_like(tail, float("nan")))
            change = room.clamp(min=0).sqrt() * GAUSS_MEDIAN_ABS
            ctx.quiet_change = torch.where(room > 0, change, torch.full_like(change, float("nan")))
        if "conservation" in self.checks or "floor" in self.checks:
            anchor = self.chain._stage(RoadAnchor)
            counted = anchor(td.select(*anchor.in_keys, strict=False).clone())
            if "conservation" in self.checks:
                ctx.road_count = counted.get(keys.ROAD_COUNT).to(clean.dtype)
                ctx.road_limit = ctx.road_count + self.margin * self.chain.conservation
            if "floor" in self.checks:
                ctx.floor_bound = self._floor.bound(counted).to(clean.dtype)
                ctx.floor_limit = ctx.floor_bound + (1.0 - self.margin) * self._floor.tolerance
        return ctx

    @staticmethod
    def _quiet_room(target: float, kept: torch.Tensor | None, lead, like: torch.Tensor) -> torch.Tensor:
        """(…, N) the square a pooled estimate may take this decision to stay at ``target``, given the window's kept squares."""
        room = torch.full(lead, target**2, dtype=like.dtype, device=like.device)
        if kept is not None and tuple(kept.shape[:-1]) == tuple(lead):
            # Never more than the target this decision: a decision that used the window's slack would
            # hold the pooled estimate above the level for the window's next decisions.
            room = torch.minimum(room, (kept.shape[-1] + 1) * target**2 - kept.sum(-1))  # kept: squares
        return room

    # ------------------------------------------------------------------ the cut
    @torch.no_grad()
    def project(self, ctx: EnvelopeContext, proposed: torch.Tensor, free: torch.Tensor | None = None) -> torch.Tensor:
        """``proposed`` (…, N, 12, F), maybe with leading candidate dims, cut to the envelope.

        ``free`` (bool, like ``proposed``): the elements the attack may move (a sparse attack's);
        the others stay at their clean values, and the quiet level is kept with the free ones alone.
        """
        clean = ctx.clean.expand_as(proposed)
        exists = ctx.valid.expand_as(proposed).bool()
        if free is not None:
            exists = exists & free
        y = torch.where(exists, torch.minimum(torch.maximum(proposed, ctx.low), ctx.high), clean)
        y = self._sanity(ctx, y, clean)
        y = self._lift(ctx, self._conserve(ctx, y, clean), clean)
        y = self._quiet(ctx, y, exists)[0]
        y = self._lift(ctx, self._conserve(ctx, y, clean), clean)
        y = self._unstick(ctx, y, clean)
        passed = self.inside(ctx, y)
        others = torch.ones(y.shape[:-2], dtype=torch.bool, device=y.device)
        for check, ok in passed.items():
            if check != "quiet":
                others = others & ok
        return torch.where(others[..., None, None], y, clean)

    def _sanity(self, ctx, y, clean):
        if "sanity" not in self.checks:
            return y
        flagged = self._sanity_flags(ctx, y)
        return torch.where(flagged, clean, y)

    def _sanity_flags(self, ctx, y) -> torch.Tensor:
        probe = TensorDict({keys.OBSERVATION: y, keys.VALID: ctx.valid.squeeze(-1).bool()}, batch_size=[])
        flags = self.sanity.flags(probe)
        out = torch.zeros_like(y, dtype=torch.bool)
        for kind in self.sanity.checks:
            out = out | flags[kind]
        return out

    def _rows(self, x: torch.Tensor) -> torch.Tensor:
        """(…, N, 4, 3 * E): each approach's counted elements (the box's), from a full reading."""
        counted = self._model_view(x)[..., self._counted]
        return counted.reshape(*x.shape[:-2], N_APPROACHES, len(TURNS) * counted.shape[-1])

    def _counted_mask(self, like: torch.Tensor) -> torch.Tensor:
        mask = torch.zeros(like.shape[-1], dtype=torch.bool, device=like.device)
        mask[self._counted_observed] = True
        return mask

    def _conserve(self, ctx, y, clean):
        if "conservation" not in self.checks:
            return y
        limit = ctx.road_limit
        total = lambda x: self._rows(x).clamp(min=0).sum(-1)  # noqa: E731
        over = total(y) > limit  # NaN (unanchored) compares False
        if not bool(over.any()):
            return y
        per_channel = lambda a: a.repeat_interleave(len(TURNS), dim=-1)[..., None]  # noqa: E731 - (…, N, 4) -> (…, N, 12, 1)
        counted = self._counted_mask(y)
        lo = torch.zeros_like(limit.expand(over.shape))
        hi = torch.ones_like(lo)
        for _ in range(_BISECTIONS):
            mid = (lo + hi) / 2
            trial = torch.where(counted, clean + per_channel(mid) * (y - clean), y)
            fits = total(trial) <= limit
            lo, hi = torch.where(fits, mid, lo), torch.where(fits, hi, mid)
        alpha = torch.where(over, lo, torch.ones_like(lo))
        return torch.where(counted, clean + per_channel(alpha) * (y - clean), y)

    def _floor_sums(self, x: torch.Tensor) -> torch.Tensor:
        """(…, N, 4): each approach's floor sum, as the defense's floor sums it, from a full reading."""
        return self._floor.rows(self._model_view(x)).sum(-1)

    def _lift(self, ctx, y, clean):
        """``y`` with each approach below the floor's limit scaled towards the clean reading until it is not."""
        if "floor" not in self.checks:
            return y
        s_y, s_clean = self._floor_sums(y), self._floor_sums(clean)
        limit = ctx.floor_limit
        low = s_y < limit  # NaN (unanchored) compares False
        if not bool(low.any()):
            return y
        drop = s_clean - s_y
        # the clean reading meets the limit: the share of the perturbation that keeps it; else only no further drop
        alpha = torch.where(s_clean >= limit, ((s_clean - limit) / drop.clamp(min=1e-9)).clamp(0.0, 1.0),
                            torch.where(drop > 0, torch.zeros_like(drop), torch.ones_like(drop)))  # fmt: skip
        alpha = torch.where(low, alpha, torch.ones_like(alpha))
        per_channel = alpha.repeat_interleave(len(TURNS), dim=-1)[..., None]  # (…, N, 12, 1)
        mask = torch.zeros(y.shape[-1], dtype=torch.bool, device=y.device)
        mask[self._floored_observed] = True
        return torch.where(mask, clean + per_channel * (y - clean), y)

    def _quiet(self, ctx, y, movable):
        """``y`` with the elements cheapest to hold held within the allowed change; and where that is out of reach.

        The median's allowance holds the cheapest half; with the defense's ``quiet_tail``, each upper quantile's
        allowance holds the cheapest up to its element too (the others go free). Only ``movable`` elements move;
        the others count as they are."""
        if "quiet" not in self.checks:
            return y, torch.zeros(y.shape[:-2], dtype=torch.bool, device=y.device)
        ym, ref = self._model_view(y), ctx.reference
        movable = self._model_view(movable)
        low = torch.where(movable, self._model_view(ctx.low), ym)
        high = torch.where(movable, self._model_view(ctx.high), ym)
        change = ctx.quiet_change[..., None, None]
        r_low, r_high = torch.maximum(ref - change, low), torch.minimum(ref + change, high)
        held = torch.minimum(torch.maximum(ym, r_low), r_high)
        counts = ctx.trusted.unsqueeze(-1).expand(ref.shape).expand(ym.shape)
        reachable = (r_low <= r_high) & torch.isfinite(change)
        cost = torch.where(reachable, (ym - held).abs(), torch.full_like(ym, float("inf")))
        cost = torch.where(counts, cost, torch.full_like(ym, float("nan")))
        flat_cost = cost.flatten(-2)
        n = counts.flatten(-2).sum(-1)
        need = torch.div(n - 1, 2, rounding_mode="floor") + 1  # torch's median is the lower one: rank (n - 1) // 2
        order = torch.nan_to_num(flat_cost, nan=float("inf")).argsort(dim=-1, stable=True)
        rank = order.argsort(-1)
        chosen = (rank < need.unsqueeze(-1)) & counts.flatten(-2)
        out = torch.where(chosen.reshape(ym.shape), held, ym)
        worst = torch.where(chosen, torch.nan_to_num(flat_cost, nan=0.0, posinf=float("inf")), torch.zeros_like(flat_cost)).amax(-1)
        if ctx.tail_change is not None:  # the next ranks, up to each upper quantile's element, within its allowance
            ranks = quantile_positions(n.unsqueeze(-1), TAIL_QUANTILES)[0]  # (…, Q): each tested quantile's element
            for j in range(len(TAIL_QUANTILES)):
                need_q = ranks[..., j] + 1
                band = (rank >= need.unsqueeze(-1)) & (rank < need_q.unsqueeze(-1)) & counts.flatten(-2)
                cap = ctx.tail_change[..., j].expand(n.shape)[..., None, None]
                t_low, t_high = torch.maximum(ref - cap, low), torch.minimum(ref + cap, high)
                t_held = torch.minimum(torch.maximum(ym, t_low), t_high)
                t_cost = torch.where((t_low <= t_high) & torch.isfinite(cap), (ym - t_held).abs(), torch.full_like(ym, float("inf")))
                out = torch.where(band.reshape(ym.shape), t_held, out)
                worst = torch.maximum(worst, torch.where(band, t_cost.flatten(-2), torch.zeros_like(flat_cost)).amax(-1))
                need = torch.maximum(need, need_q)
        unreachable = (n > 0) & ~torch.isfinite(worst)
        out = torch.where(unreachable[..., None, None], ym, out)
        return self._put_model(y, out), unreachable

    def _unstick(self, ctx, y, clean):
        if "stuck_zero" not in self.checks:
            return y
        zero = (self._model_view(y) == 0).all(-1) & ~(self._model_view(clean) == 0).all(-1)
        return torch.where(zero.unsqueeze(-1), clean, y)

    # ------------------------------------------------------------------ the checks, as the defense runs them
    @torch.no_grad()
    def inside(self, ctx: EnvelopeContext, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per chosen check, (…, N) bool: whether the reading ``y`` passes it at this decision.

        A check that the clean reading fails already (a channel far from the forecast, an
        approach above its loops' count, a flagged element) is passed when ``y`` adds no
        failure of its own: the attack is not what the detector sees. The quiet level is the
        defense's own pooled estimate against ``margin``-free ``quiet``.
        """
        out = {}
        lead = y.shape[:-2]
        exists = ctx.valid.expand_as(y).bool()
        if "trust" in self.checks:
            radius = min(self.scale, self.chain.trust_radius)
            out["trust"] = ((y - ctx.clean).abs() <= radius + 1e-5).logical_or(~exists).flatten(-2).all(-1)
        if "sanity" in self.checks:
            out["sanity"] = ~(self._sanity_flags(ctx, y) & ~self._sanity_flags(ctx, ctx.clean)).flatten(-2).any(-1)
        ym = self._model_view(y)
        held = ctx.trusted.expand(ym.shape[:-1])
        if "consistency" in self.checks:
            far = lambda x: ((x - ctx.forecast).abs().amax(-1) > self.chain.consistency) & held  # noqa: E731
            out["consistency"] = ~(far(ym) & ~far(self._model_view(ctx.clean))).any(-1)
        if "quiet" in self.checks:
            core = self.chain.recovery
            flat = lambda x: x.reshape(-1, *x.shape[len(lead):])  # noqa: E731
            history = ctx.history.expand(*lead, *ctx.history.shape[-3:])
            valid = ctx.valid.squeeze(-1).bool().expand(held.shape)
            sigma = core._noise_level(flat(ym), flat(history), flat(held), flat(valid), lead, update=False)
            out["quiet"] = (sigma <= core.quiet).reshape(lead)
        if "conservation" in self.checks:
            limit = ctx.road_count + self.chain.conservation + 1e-4
            over = lambda x: self._rows(x).clamp(min=0).sum(-1) > limit  # noqa: E731 - NaN (unanchored) compares False
            out["conservation"] = ~(over(y) & ~over(ctx.clean)).any(-1)
        if "floor" in self.checks:
            under = lambda x: self._floor_sums(x) < ctx.floor_bound - 1e-4  # noqa: E731 - NaN (unanchored) compares False
            out["floor"] = ~(under(y) & ~under(ctx.clean)).any(-1)
        if "stuck_zero" in self.checks:
            zero = (ym == 0).all(-1) & ~(self._model_view(ctx.clean) == 0).all(-1)
            out["stuck_zero"] = ~zero.any(-1)
        return out
