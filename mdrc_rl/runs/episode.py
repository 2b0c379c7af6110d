"""One closed-loop episode: a scenario, a controller, a seed, metrics out."""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch
from torchrl.envs import Compose, TransformedEnv
from tqdm.auto import tqdm

from mdrc_rl import keys
from mdrc_rl.configs import option_from_spec
from mdrc_rl.controllers import make_controller, required_features
from mdrc_rl.envs import DEFAULT_FEATURES, TrafficSignalEnv
from mdrc_rl.layout import PHASES_8
from mdrc_rl.phases import phase_matrix
from mdrc_rl.runs.fidelity import (
    ControlFidelity,
    action_on,
    gain_and_spread,
    moment_sums,
    policy_decider,
    rule_based_deciders,
    same_bits,
)


def episode_features(controller: str, features: Sequence[str] = DEFAULT_FEATURES) -> tuple[str, ...]:
    """The configured features plus whatever the controller reads, in a stable order.

    Examples:
        >>> episode_features("max_pressure")
        ('pressure', 'running', 'raw_pressure')
    """
    out = list(features)
    out += [f for f in required_features(controller) if f not in out]
    return tuple(out)


def run_episode(
    scenario,
    controller,
    seed: int = 0,
    *,
    attack=None,
    defense=None,
    on_step=None,
    progress: bool = True,
    **env_cfg,
) -> dict:
    """Run one episode of ``controller`` on ``scenario`` and return its metrics.

    The env is opened and closed here (libsumo holds one simulation per process), so
    episodes can run one after another in a process.

    Args:
        scenario: Anything :func:`mdrc_rl.scenarios.load_scenario` takes: a registry name,
            a city's files, a mapping of those, or a built scenario.
        controller: A name from :data:`mdrc_rl.controllers.CONTROLLERS`, or a mapping with
            that ``name`` and a learned controller's ``checkpoint`` file or ``transfer_from``
            city (see :func:`mdrc_rl.controllers.learned.load_controller`).
        seed: SUMO seed; the attack's and the defense's draws are seeded with it too.
        attack: An attack config (see :func:`mdrc_rl.transforms.make_attack`), or an option spec
            (``"mad:scale=4.0"``, :func:`mdrc_rl.configs.option_from_spec`), put between
            the sensors and the controller; policy-aware attacks query the controller, or the
            defense followed by the controller when the config says ``knows_defense: true``.
        defense: A defense config (see :func:`mdrc_rl.transforms.defense_factory.make_defense`)
            or an option spec (``"mdrc"``: the deployable defense; ``"mdrc_paper"``: the paper's),
            put after the attack, in front of the controller.
        on_step: Called with every TensorDict the controller sees (reset included).
        progress: Show a progress bar over decisions.
        **env_cfg: Keyword arguments of :class:`TrafficSignalEnv`.

    Returns:
        The metrics dict of :mod:`mdrc_rl.envs.metrics` plus ``scenario``, ``controller``,
        ``attack`` (its label), ``defense``, ``seed``, ``decisions``, ``wall_seconds``;
        under an attack or defense, ``attack_seconds_per_decision`` /
        ``defense_seconds_per_decision`` and the fidelity of what the controller saw
        (``observed_*``) and of what the sensors delivered (``received_*``) against the
        clean state (:class:`Fidelity`); with the defense's sanity check, ``sanity_flags``
        (channels it flagged, per kind, see :class:`~mdrc_rl.transforms.SensorSanityCheck`);
        with MDRC, ``denoised_share`` and ``capped_share`` (intersection-decisions denoised, and
        those whose noise level was beyond the schedule's reach, so denoising started at T);
        with a recovery that keeps what it received, ``decisions_changed``: the share of
        intersection-decisions where the controller's action on the recovered state differs
        from its action on the delivered one. Without a sanity check that flags absurd readings
        (no defense, ``sanity: false``), an :class:`~mdrc_rl.transforms.sanity.AbsurdReadingClamp`
        sits in front of the controller: ``absurd_clamped`` (only when > 0, with a
        ``RuntimeWarning``) counts the readings it clamped. A defense whose model recovers fewer
        features than the env observes reports the others as ``passed_through`` (and warns when
        the controller reads one of them).
    """
    from mdrc_rl.transforms import attack_label, make_attack
    from mdrc_rl.transforms.attacks.factory import as_config_dict
    from mdrc_rl.transforms.defense_factory import (
        make_defense,
        needs_road_flows,
        recovery_of,
        sanity_check_of,
    )
    from mdrc_rl.transforms.sanity import AbsurdReadingClamp

    attack, defense = (option_from_spec(g, c) if isinstance(c, str) else c for g, c in (("attack", attack), ("defense", defense)))
    label = attack_label(attack)
    defense_cfg = as_config_dict(defense)
    controller_cfg = {"name": controller} if isinstance(controller, str) else dict(controller)
    controller = controller_cfg["name"]
    features = episode_features(controller, env_cfg.pop("features", DEFAULT_FEATURES))
    attack_cfg = as_config_dict(attack)
    if needs_road_flows(defense_cfg, attack_cfg):  # the defense or the attack reads the loops
        env_cfg["road_flows"] = True
    base_env = TrafficSignalEnv(scenario, seed=seed, features=features, **env_cfg)
    env = base_env
    try:
        policy = controller_policy(controller_cfg, base_env)
        defense_t = make_defense(defense_cfg, features, attack=attack_cfg, seed=seed)
        attack_t = make_attack(attack_cfg, policy=policy, seed=seed, defense=defense_t)
        timers = {}
        for role, transform in (("attack", attack_t), ("defense", defense_t)):
            if transform is not None:
                timers[role] = _TimedTransform(transform)
        clamp = None if _checks_absurd(defense_t) else AbsurdReadingClamp(features)
        stages = [*timers.values(), *([] if clamp is None else [clamp])]
        if stages:
            env = TransformedEnv(base_env, Compose(*stages))
        fidelity = Fidelity(episode_control_fidelity(base_env, controller, policy)) if timers else None
        changed = _ChangedDecisions() if defense_t is not None else None
        n_decisions = int(base_env.episode_seconds // base_env.decision_interval)
        start = time.perf_counter()
        td = env.reset()
        name = getattr(base_env.scenario, "name", str(scenario))
        desc = f"{name} {controller}" + ("" if label == "none" else f" {label}")
        desc += "" if defense_cfg["name"] == "none" else f" +{defense_cfg['name']}"
        bar = tqdm(total=n_decisions, desc=desc, disable=not progress, unit="dec")
        decisions = 0
        with torch.no_grad():
            while True:
                if fidelity is not None:
                    fidelity.update(td)
                if on_step is not None:
                    on_step(td)
                td = policy(td)
                if changed is not None:
                    changed.update(policy, td)
                td = env.step(td)
                decisions += 1
                bar.update(1)
                td = td["next"]
                if bool(td.get(keys.DONE).all()):
                    break
        bar.close()
        wall = time.perf_counter() - start
        metrics = base_env.episode_metrics()
    finally:
        env.close()
    out = {
        "scenario": name,
        "controller": controller,
        "attack": label,
        "defense": defense_label(defense_cfg),
        "seed": seed,
        "decisions": decisions,
        "wall_seconds": wall,
        **metrics,
    }
    for role, timer in timers.items():
        out[f"{role}_seconds_per_decision"] = timer.seconds / max(timer.calls, 1)
    if fidelity is not None:
        out.update(fidelity.summary())
    check = sanity_check_of(defense_t)
    if check is not None:
        out["sanity_flags"] = dict(check.flag_counts)
    if clamp is not None and clamp.clamped:
        out["absurd_clamped"] = clamp.clamped
        warnings.warn(f"{name} {controller}: {clamp.clamped} absurd sensor readings (beyond what the lanes could hold "
                      "by far) reached the controller with no sanity check in front; clamped to the lanes' range "
                      "(docs/sensing.md, 'Without a defense')", RuntimeWarning, stacklevel=2)  # fmt: skip
    recovery = recovery_of(defense_t) if defense_t is not None else None
    passed = tuple(getattr(recovery, "passed_through", ()) or ())
    if passed:
        out["passed_through"] = list(passed)
        read = [f for f in required_features(controller) if f in passed]
        if read:
            warnings.warn(f"{controller} reads {read}, which the defense's model does not recover: they reach it as "
                          "received, undefended (docs/sensing.md, 'Features the model was not trained on')",
                          RuntimeWarning, stacklevel=2)  # fmt: skip
    if isinstance(getattr(recovery, "stats", None), dict) and recovery.stats.get("intersection_decisions"):
        stats = recovery.stats
        out["denoised_share"] = stats["denoised"] / stats["intersection_decisions"]
        out["capped_share"] = stats["capped"] / stats["intersection_decisions"]
        if getattr(recovery, "stuck_zero", 0.0):
            out["stuck_zero"] = stats["stuck_zero"]
        if getattr(recovery, "consistency", 0.0):
            out["inconsistent"] = stats["inconsistent"]
        if getattr(recovery, "trust_radius", 0.0):
            out["trust_clamped"] = stats["trust_clamped"]
        if getattr(recovery, "conservation", 0.0):
            out.update({k: stats[k] for k in ("silent_busy", "conservation_cut", "loop_tamper")})
            if getattr(recovery, "conservation_spread", False):
                out["box_spread"] = stats["box_spread"]
        if getattr(recovery, "silent_window", 0):
            out["silent_crossing"] = stats["silent_crossing"]
        if getattr(recovery, "floor", 0.0):
            out["floor_raised"] = stats["floor_raised"]
        if getattr(recovery, "phase_test", 0.0):
            out["phase_shifted_share"] = stats["phase_shifted"] / stats["intersection_decisions"]
        if getattr(recovery, "offset_test", 0.0):
            out["offset_shifted_share"] = stats["offset_shifted"] / stats["intersection_decisions"]
    if changed is not None and changed.total:
        out["decisions_changed"] = changed.changed / changed.total
    return out


def _checks_absurd(defense) -> bool:
    """Whether a defense's sanity check flags absurd readings (``absurd``, or the stricter ``over_capacity``)."""
    from mdrc_rl.transforms.defense_factory import sanity_check_of

    check = sanity_check_of(defense) if defense is not None else None
    return check is not None and bool({"absurd", "over_capacity"} & set(check.checks))


def controller_policy(cfg: dict, env):
    """The policy a controller config asks for: shipped, from a checkpoint file, or transferred."""
    from mdrc_rl.controllers.learned import load_controller

    if cfg.get("checkpoint"):
        return load_controller(cfg["name"], path=cfg["checkpoint"], env=env)
    if cfg.get("transfer_from"):
        return make_controller(cfg["name"], env, transfer_from=cfg["transfer_from"])
    return make_controller(cfg["name"], env)


def defense_label(cfg: dict) -> str:
    """A short label of a defense config.

    Examples:
        >>> defense_label({"name": "mdrc", "model": "jinan_2", "noise_std": "estimate"})
        'mdrc_jinan_2_estimate'
        >>> defense_label({"name": "none"})
        'none'
    """
    if cfg.get("name", "none") == "none":
        return "none"
    model = Path(str(cfg.get("model", ""))).stem
    noise = cfg.get("noise_std", "from_attack")
    label = f"{cfg['name']}_{model}" + ("" if noise == "from_attack" else f"_{noise}")
    if cfg.get("bound", "training") != "training":
        label += f"_{cfg['bound']}bound"
    if cfg.get("stuck_zero"):
        label += f"_stuck{float(cfg['stuck_zero']):g}"
    if cfg.get("consistency"):
        label += f"_consist{float(cfg['consistency']):g}"
    if cfg.get("inconsistent", "boxed") != "boxed":
        label += f"_{cfg['inconsistent']}"
    if cfg.get("consistency_share"):
        label += f"_whole{float(cfg['consistency_share']):g}"
    if cfg.get("trust_radius"):
        label += f"_trust{float(cfg['trust_radius']):g}"
    if cfg.get("conservation"):
        label += f"_conserve{float(cfg['conservation']):g}"
    if cfg.get("conservation") and cfg.get("conservation_spread"):
        label += "_spread"
    if cfg.get("silent_window"):
        label += f"_silent{int(cfg['silent_window'])}"
    if cfg.get("floor"):
        label += f"_floor{float(cfg['floor']):g}"
    if cfg.get("quiet_tail"):
        label += f"_tail{float(cfg['quiet_tail']):g}"
    if cfg.get("phase_test"):
        label += f"_phase{float(cfg['phase_test']):g}"
    if cfg.get("offset_test"):
        label += f"_offset{float(cfg['offset_test']):g}"
    if cfg.get("phase_level", "pooled") != "pooled":
        label += f"_phase{cfg['phase_level']}"
    if cfg.get("eta"):
        label += f"_eta{float(cfg['eta']):g}"
    if int(cfg.get("ensemble", 1)) > 1:
        label += f"_ens{int(cfg['ensemble'])}"
    if cfg.get("warm_start", "received") != "received":
        label += f"_warm{cfg['warm_start']}"
    if cfg.get("sampler", "ddim") != "ddim" and cfg["name"] != "mdrc_ddpm":
        label += f"_{cfg['sampler']}"
    if cfg.get("start_step") is not None:
        label += f"_k{int(cfg['start_step'])}"
    if int(cfg.get("repeats", 50)) != 50:
        label += f"_rep{int(cfg['repeats'])}"
    sanity = cfg.get("sanity", True)
    return label + ("_nosanity" if sanity is False else "" if sanity is True else "_" + "+".join(sanity))


class _ChangedDecisions:
    """Counts the decisions a defense changes: the controller's action on what the defense
    passed on against its action, on the same decision, on what the sensors delivered.

    Asking the controller a second time is the one cost of the defended loop beyond the
    defense itself (as much as one decision of the controller), so it is skipped when the
    defense passed on, bit for bit, what it received: a controller is a function of the
    TensorDict it reads, and that TensorDict is then the same.
    """

    def __init__(self) -> None:
        self.changed, self.total = 0, 0

    def update(self, policy, td) -> None:
        received = td.get(keys.OBSERVATION_RECEIVED, None)
        if received is None:
            return
        action = td.get(keys.ACTION)
        self.total += int(action.numel())
        if same_bits(received, td.get(keys.OBSERVATION)):
            return
        self.changed += int((action_on(policy, td, received) != action).sum())


class Fidelity:
    """MAE, RMSE and PSNR against the clean state, over existing channels and all features.

    Under a sensor failure, ``masked_*`` are the same metrics of what the controller saw
    over the failed channels alone (the part the recovery had to fill in).

    PSNR = 10 log10(peak^2 / MSE) with peak the largest absolute clean value of the episode.
    ``*_phase_bias`` is the mean signed error along the phase in force: (value - clean) counted
    + on the channels that phase serves and - on every other existing channel, over all features.
    Positive: the phase in force looks more loaded against the others than it is, which keeps a
    pressure controller on it (the phase-aware ``hold`` pattern at scale s delivers exactly s).
    ``*_gain`` and ``*_spread`` (per feature, :func:`~mdrc_rl.runs.fidelity.gain_and_spread`): how
    much of the clean state's variation reaches the controller, and the spread of what it reads.
    Reads ``observation`` (what the controller sees), ``observation_delivered`` or else
    ``observation_received`` (what the sensors delivered, before the sanity check and the
    recovery; the observation itself when there is no defense) and ``observation_clean``.

    Args:
        control: Optional :class:`~mdrc_rl.runs.fidelity.ControlFidelity`, given the same states
            each decision: its bias, pressure-order and decision-agreement metrics join the summary.
    """

    def __init__(self, control: ControlFidelity | None = None) -> None:
        self.control = control
        self.abs = {"observed": 0.0, "received": 0.0}
        self.sq = {"observed": 0.0, "received": 0.0}
        self.count, self.peak = 0, 0.0
        self.masked_abs, self.masked_sq, self.masked_count = 0.0, 0.0, 0
        self.phase_bias = {"observed": 0.0, "received": 0.0}
        self._served = phase_matrix(PHASES_8).bool()  # the phase bits are one-hot over the 8-phase order
        self._phase_seen = False
        self.moments = {"observed": 0.0, "received": 0.0}  # per-feature sums of gain_and_spread

    def update(self, td) -> None:
        delivered = td.get(keys.OBSERVATION_DELIVERED, None)  # before a sanity check, if any
        if delivered is None:
            delivered = td.get(keys.OBSERVATION_RECEIVED, None)
        clean = td.get(keys.OBSERVATION_CLEAN, None)
        if clean is None:  # no attack: what the sensors delivered is the true state
            clean = delivered
        if clean is None:
            return
        valid = td.get(keys.VALID).unsqueeze(-1).expand_as(clean)
        observed = td.get(keys.OBSERVATION)
        received = observed if delivered is None else delivered
        phase = td.get(keys.PHASE, None)
        sign = None
        if phase is not None:
            served = self._served[phase.argmax(-1)].unsqueeze(-1).expand_as(clean)
            sign = torch.where(served, 1.0, -1.0).to(clean.dtype)[valid]
            self._phase_seen = True
        for role, value in (("observed", observed), ("received", received)):
            err = (value - clean)[valid]
            self.abs[role] += float(err.abs().sum())
            self.sq[role] += float((err**2).sum())
            if sign is not None:
                self.phase_bias[role] += float((err * sign).sum())
            self.moments[role] = self.moments[role] + moment_sums(clean, value, td.get(keys.VALID))
        if self.control is not None:
            self.control.update(td, clean, {"observed": observed, "received": received})
        self.count += int(valid.sum())
        self.peak = max(self.peak, float(clean[valid].abs().max()) if valid.any() else 0.0)
        failed = td.get(keys.SENSOR_FAILED, None)
        if failed is not None:  # the failed sensors alone: what RePaint had to fill in
            failed = failed.bool().unsqueeze(-1).expand_as(clean) & valid
            err = (observed - clean)[failed]
            self.masked_abs += float(err.abs().sum())
            self.masked_sq += float((err**2).sum())
            self.masked_count += int(failed.sum())

    def summary(self) -> dict:
        out = {}
        n = max(self.count, 1)
        for role in ("observed", "received"):
            mse = self.sq[role] / n
            out[f"{role}_mae"] = self.abs[role] / n
            out[f"{role}_rmse"] = math.sqrt(mse)
            out[f"{role}_psnr"] = 10 * math.log10(self.peak**2 / mse) if mse > 0 and self.peak > 0 else float("inf")
            if self._phase_seen:
                out[f"{role}_phase_bias"] = self.phase_bias[role] / n
            if torch.is_tensor(self.moments[role]):
                out[f"{role}_gain"], out[f"{role}_spread"] = gain_and_spread(self.moments[role])
        if self.masked_count:
            mse = self.masked_sq / self.masked_count
            out["masked_mae"], out["masked_rmse"] = self.masked_abs / self.masked_count, math.sqrt(mse)
            out["masked_psnr"] = 10 * math.log10(self.peak**2 / mse) if mse > 0 and self.peak > 0 else float("inf")
        if self.control is not None:
            out.update(self.control.summary())
        return out


def episode_control_fidelity(env, controller: str, policy) -> ControlFidelity:
    """The control fidelity of a closed-loop episode: the pressure controllers its features allow and its own controller.

    The episode's controller is asked through its TensorDictModule (learned ones included), so
    its agreement is the share of its decisions the attack and defense left as on the clean state.
    """
    deciders = rule_based_deciders(env.phase_matrix, env.phase_available, env.features)
    deciders[controller] = policy_decider(policy)
    return ControlFidelity(env.phase_matrix, env.phase_available, env.features, deciders)


class _TimedTransform(Compose):
    """Wraps a transform and sums the time spent in it on reset and step."""

    def __init__(self, transform) -> None:
        super().__init__(transform)
        self.seconds, self.calls = 0.0, 0

    def _timed(self, fn, *args):
        start = time.perf_counter()
        out = fn(*args)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out

    def _step(self, tensordict, next_tensordict):
        return self._timed(super()._step, tensordict, next_tensordict)

    def _reset(self, tensordict, tensordict_reset):
        return self._timed(super()._reset, tensordict, tensordict_reset)
