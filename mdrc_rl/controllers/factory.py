"""Build a controller for an env by name."""

from __future__ import annotations

from pathlib import Path

from tensordict.nn import TensorDictModule

from mdrc_rl import keys
from mdrc_rl.controllers.learned import LEARNED, controller_checkpoint, load_controller
from mdrc_rl.controllers.rule_based import AdvancedMaxPressure, FixedTime, MaxPressure

#: Rule-based controller name -> the observation features it reads.
RULE_BASED: dict[str, tuple[str, ...]] = {
    "fixed_time": (),
    "max_pressure": ("raw_pressure",),
    "advanced_max_pressure": ("pressure", "running"),
}
#: Every controller name -> the observation features it reads.
CONTROLLERS: dict[str, tuple[str, ...]] = {
    **RULE_BASED,
    **{name: features for name, (features, _reward) in LEARNED.items()},
}


def required_features(name: str) -> tuple[str, ...]:
    """Features an env must observe for controller ``name``.

    Examples:
        >>> required_features("max_pressure")
        ('raw_pressure',)
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {sorted(CONTROLLERS)}")
    return CONTROLLERS[name]


def make_controller(name: str, env, transfer_from: str | Path | None = None) -> TensorDictModule:
    """A TensorDictModule controlling ``env`` (a :class:`TrafficSignalEnv`).

    It reads ``("agents", "observation")`` (and the phase or clock where the rule needs
    them) and writes ``("agents", "action_value")`` and ``("agents", "action")``.

    Learned controllers (``advanced_mplight``, ``advanced_colight``) load the checkpoint
    shipped for the env's scenario and must match its layout exactly; with
    ``transfer_from`` (a city with a shipped checkpoint, or a checkpoint file) they run
    that checkpoint zero-shot on this city (see :func:`~mdrc_rl.controllers.load_controller`).

    Raises:
        ValueError: the name is unknown, the env lacks a feature the controller reads, or
            ``transfer_from`` is given for a rule-based controller or cannot transfer.
    """
    needed = required_features(name)
    if name in LEARNED:
        return load_controller(name, env.scenario.name, env=env, transfer_from=transfer_from)
    controller_checkpoint(name, env.scenario.name, transfer_from)  # refuses transfer_from here
    missing = [f for f in needed if f not in env.features]
    if missing:
        raise ValueError(
            f"controller {name!r} reads features {needed} but the env observes "
            f"{env.features}; create the env with features including {missing}"
        )
    idx = {f: env.features.index(f) for f in env.features}
    matrix, available = env.phase_matrix, env.phase_available
    out_keys = [keys.ACTION_VALUE, keys.ACTION]
    if name == "fixed_time":
        module = FixedTime(matrix, env.decision_interval, yellow=env.yellow, phase_available=available)
        return TensorDictModule(module, in_keys=[keys.OBSERVATION, keys.SIM_TIME], out_keys=out_keys)
    if name == "max_pressure":
        module = MaxPressure(matrix, idx["raw_pressure"], phase_available=available)
        return TensorDictModule(module, in_keys=[keys.OBSERVATION], out_keys=out_keys)
    module = AdvancedMaxPressure(matrix, idx["pressure"], idx["running"], phase_available=available)
    return TensorDictModule(module, in_keys=[keys.OBSERVATION, keys.PHASE], out_keys=out_keys)
