"""The config groups: scenario, env, controller, attack and defense, as dataclasses.

These dataclasses are the one source of every default. They are registered as Hydra
structured configs (:mod:`mdrc_rl.runs.config`), so ``attack=mad attack.scale=4.0`` picks
the ``mad`` option of the ``attack`` group and changes one of its fields; a field that does
not exist is an error. The same options build the configs of a report grid from specs such
as ``"mad:scale=4.0,queries=64"`` (:func:`mdrc_rl.configs.option_from_spec`).

Examples:
    >>> ATTACK_OPTIONS["mask_50"]().directions
    ['W', 'E']
    >>> round(NoiseAttackConfig(name="uniform", scale=3.0).noise_std(), 4), SensorFailureConfig().noise_std()
    (1.7321, 0.0)
    >>> DEFENSE_OPTIONS["mdrc"]().steps, DEFENSE_OPTIONS["mdrc"]().noise_std, DEFENSE_OPTIONS["mdrc_paper"]().noise_std
    (4, 'estimate', 'from_attack')
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

#: Option name of the ``attack`` group -> its config (a dataclass, or a function making a preset of one).
ATTACK_OPTIONS: dict[str, Any] = {}
#: Option name of the ``defense`` group -> its config.
DEFENSE_OPTIONS: dict[str, Any] = {}


def attack_option(option: str):
    """Class decorator: the config dataclass is the ``attack`` group's option ``option``.

    ``attack=<option>`` on the command line and ``<option>:key=value`` specs then pick it;
    its class registers with :func:`mdrc_rl.transforms.attacks.register_attack` under the
    dataclass's ``name`` (docs/contributing.md).
    """
    return _option(ATTACK_OPTIONS, "attack", option)


def defense_option(option: str):
    """Class decorator: the config dataclass is the ``defense`` group's option ``option``."""
    return _option(DEFENSE_OPTIONS, "defense", option)


def _option(options: dict, group: str, option: str):
    def register(cls):
        if option in options and options[option] is not cls:
            raise ValueError(f"{group} option {option!r} is {options[option].__qualname__} already")
        options[option] = cls
        return cls

    return register


def option_class(group: str, name: str) -> type:
    """The config dataclass of the ``attack``, ``defense`` or ``controller`` option whose ``name`` field is ``name``.

    Examples:
        >>> option_class("attack", "uniform").__name__, option_class("attack", "sensor_failure").__name__
        ('NoiseAttackConfig', 'SensorFailureConfig')

    Raises:
        ValueError: no option of the group has that name.
    """
    groups = {"attack": ATTACK_OPTIONS, "defense": DEFENSE_OPTIONS, "controller": CONTROLLER_OPTIONS}
    if group not in groups:
        raise ValueError(f"no options for group {group!r}; expected one of {sorted(groups)}")
    for make in groups[group].values():
        node = make()
        if node.name == name:
            return type(node)
    raise ValueError(f"unknown {group} {name!r}; expected one of {sorted({m().name for m in groups[group].values()})}")


#: What ``scenario.unmappable`` may say of the signals the 12-channel layout cannot map.
UNMAPPABLE = ("error", "skip")

# The values each choice field accepts: the one list, checked with the other values before a
# run (:mod:`mdrc_rl.configs.checks`) and by the classes that take them.
#: Per-channel sensor features (:mod:`mdrc_rl.envs.features` computes them).
FEATURES = ("pressure", "running", "queue", "count", "raw_pressure", "outgoing_queue")
#: ``env.reward``.
REWARDS = ("queue", "pressure")
#: ``method`` of ``mad`` / ``minq``.
QUERY_METHODS = ("query", "pgd")
#: ``objective`` of ``minq``.
MINQ_OBJECTIVES = ("auto", "q_values", "action")
#: ``resample`` of ``kriging``.
RESAMPLES = ("episode", "step")
#: ``loss`` of ``pgd``.
PGD_LOSSES = ("margin", "ce", "minq")
#: ``pattern`` of ``phase_aware``.
PHASE_PATTERNS = ("hold", "avoid")
#: ``method`` of ``history_poison``.
POISON_METHODS = ("drift", "lookahead")
#: ``method`` of ``evade``: how it proposes a perturbation before the detectors' envelope cuts it.
EVADE_METHODS = ("pgd", "query", "hold")
#: ``checks`` of ``evade``: the defense's detectors it stays inside (``auto``: every one the defense has).
EVADE_CHECKS = ("sanity", "trust", "consistency", "quiet", "conservation", "floor", "stuck_zero")
#: ``mode`` of MDRC.
RECOVERY_MODES = ("auto", "denoise", "inpaint", "both")
#: ``when`` of MDRC.
RECOVERY_WHEN = ("always", "flagged")
#: ``bound`` of MDRC: how x_0 estimates are bounded while denoising (:meth:`~mdrc_rl.diffusion.DiffusionRecovery.denoise`).
BOUNDS = ("training", "observation")
#: ``sampler`` of MDRC: strided DDIM (Song et al. 2021) or ancestral DDPM over every step (Ho et al. 2020).
SAMPLERS = ("ddim", "ddpm")
#: ``phase_level`` of MDRC: the blind level of the phase test's second recovery.
PHASE_LEVELS = ("pooled", "own")
#: ``warm_start`` of MDRC: the history at an episode's first decision is H copies of what was received, or an
#: empty network (all zeros: every bundled scenario starts with no vehicle).
WARM_STARTS = ("received", "empty")
#: ``inconsistent`` of MDRC: what becomes of a channel the consistency check flags.
INCONSISTENT = ("boxed", "dropped")
#: The physical checks a defense's ``sanity`` list may name (the finite check always runs).
SANITY_CHECKS = ("negative", "over_capacity", "absurd")


@dataclass
class ScenarioConfig:
    """Which city runs."""

    name: str = "jinan_1"
    """A bundled scenario (``mdrc scenarios`` lists them), or a city's files: a .sumocfg, or a .net.xml with routes."""
    emergency_share: float | None = None
    """Share of trips turned into emergency vehicles (Cologne8 only); None = none."""
    routes: list[str] = field(default_factory=list)
    """Demand files (routes, trips, flows) of a city given by files; replace a .sumocfg's."""
    begin: float | None = None
    """Simulation begin (s) of a city given by files; None: its .sumocfg's, else 0."""
    duration: float | None = None
    """Episode length (s) of a city given by files; None: end - begin of its .sumocfg, else 3,600."""
    unmappable: str = "error"
    """Signals the 12-channel layout cannot map: error (refuse the city) or skip (they keep their own program)."""


@dataclass
class EnvConfig:
    """Settings of :class:`~mdrc_rl.envs.TrafficSignalEnv` (the controller's features are added)."""

    features: list[str] = field(default_factory=lambda: ["pressure", "running"])
    """Per-channel sensor features: some of pressure, running, queue, count, raw_pressure, outgoing_queue."""
    n_phases: int = 4
    """Phases per intersection."""
    decision_interval: int = 15
    """Seconds between decisions."""
    yellow: int = 5
    """Yellow seconds on a phase change (part of the decision interval)."""
    episode_seconds: float | None = None
    """Simulated seconds per episode; None: the scenario's length (3,600 s)."""
    reward: str = "queue"
    """queue or pressure."""
    reward_scale: float = 0.25
    """Factor on the reward."""
    time_to_teleport: float = 300.0
    """SUMO's jam teleport threshold in s; -1 disables teleports."""

    #: Choice field -> the values it accepts (checked before a run, :func:`~mdrc_rl.configs.checks.check_env`).
    choices: ClassVar[dict[str, tuple]] = {"reward": REWARDS}


@dataclass
class ControllerConfig:
    """The signal controller (learned ones load the checkpoint shipped for the scenario)."""

    name: str = "advanced_max_pressure"
    """fixed_time, max_pressure, advanced_max_pressure, advanced_mplight, advanced_colight."""
    checkpoint: str | None = None
    """A learned controller's checkpoint file (e.g. from train-controller on this city); None: the shipped one."""
    transfer_from: str | None = None
    """Run the checkpoint shipped for this other city zero-shot (learned controllers; layout checks still apply)."""


#: The controllers trained by DQN (``mdrc train-controller``; :data:`mdrc_rl.controllers.LEARNED`).
LEARNED_CONTROLLERS = ("advanced_mplight", "advanced_colight")
CONTROLLER_NAMES = ("fixed_time", "max_pressure", "advanced_max_pressure", "advanced_mplight", "advanced_colight")
#: Option name of the ``controller`` group -> its config (``name:transfer_from=city`` specs of ``mdrc compare``).
CONTROLLER_OPTIONS: dict[str, Any] = {name: (lambda name=name: ControllerConfig(name=name)) for name in CONTROLLER_NAMES}


# ----------------------------------------------------------------------------- attacks
@attack_option("none")
@dataclass
class NoAttackConfig:
    """No attack: the clean state."""

    name: str = "none"

    #: RobustLight's divisor d of its start step k = int((scale + 0.02) / d); None: it does not denoise.
    robustlight_divisor: ClassVar[float | None] = None

    def noise_std(self) -> float:
        """The std of the noise the attack adds, in sensor units: what ``noise_std: from_attack`` hands MDRC."""
        return 0.0


@attack_option("gaussian")
@dataclass
class NoiseAttackConfig:
    """``gaussian``: s + scale * N(0, 1); ``uniform``: s + scale * U(-1, 1), on existing channels."""

    name: str = "gaussian"
    scale: float = 3.5
    """Noise scale in sensor units."""

    #: RobustLight's depth rule k = int((scale + 0.02) / divisor) (:func:`~mdrc_rl.transforms.defense_factory.robustlight_depth`).
    robustlight_divisor: ClassVar[float | None] = 0.04

    def noise_std(self) -> float:
        """Gaussian: the scale; uniform on [-scale, scale]: scale / sqrt(3)."""
        return float(self.scale) / math.sqrt(3.0) if self.name == "uniform" else float(self.scale)


@attack_option("mad")
@dataclass
class PolicyAwareAttackConfig:
    """``mad`` (largest action difference) or ``minq`` (lowest clean Q) within |delta| <= scale."""

    name: str = "mad"
    scale: float = 3.5
    """Radius of the l-infinity ball."""
    queries: int = 32
    """Candidates evaluated per decision (the query budget)."""
    rounds: int = 4
    """Rounds the budget is spent over."""
    method: str = "query"
    """query (black box) or pgd (white box, gradients through the queried policy)."""
    pgd_steps: int = 10
    """PGD steps (method pgd)."""
    per_intersection: bool = True
    """Best candidate per intersection (true) or one for the whole network (false)."""
    objective: str = "auto"
    """What MinQ minimises: auto, q_values or action (see MinQAttack)."""
    knows_defense: bool = False
    """Query the defense followed by the controller (needs a defense)."""

    robustlight_divisor: ClassVar[float | None] = 0.05
    #: Choice field -> the values it accepts (checked before a run, :func:`~mdrc_rl.configs.checks.check_option`).
    choices: ClassVar[dict[str, tuple]] = {"method": QUERY_METHODS, "objective": MINQ_OBJECTIVES}

    def noise_std(self) -> float:
        """The scale: the corruptions of an l-inf attack sit on or near the ball's vertices."""
        return float(self.scale)


@dataclass
class DetectorConfig:
    """An imperfect fault detector after a sensor failure."""

    recall: float = 1.0
    precision: float = 1.0


@attack_option("mask_25")
@dataclass
class SensorFailureConfig:
    """Directional sensors fail: [W] is the 25% mask, [W, E] the 50% mask."""

    name: str = "sensor_failure"
    directions: list[str] = field(default_factory=lambda: ["W"])
    detector: DetectorConfig | None = None
    """None: a perfect detector (the failure mask itself)."""

    robustlight_divisor: ClassVar[float | None] = None

    def noise_std(self) -> float:
        """0: a failure adds no noise (RePaint fills what it removes)."""
        return 0.0


@attack_option("kriging")
@dataclass
class IntersectionFailureConfig:
    """All sensors of round(rate * N) random intersections fail ("kriging missing")."""

    name: str = "intersection_failure"
    rate: float = 0.125
    resample: str = "episode"
    """episode: the same intersections all episode; step: new ones every decision."""
    detector: DetectorConfig | None = None

    robustlight_divisor: ClassVar[float | None] = None
    choices: ClassVar[dict[str, tuple]] = {"resample": RESAMPLES}

    def noise_std(self) -> float:
        """0: a failure adds no noise (RePaint fills what it removes)."""
        return 0.0


@attack_option("random_missing")
@dataclass
class RandomMissingConfig:
    """Channels drop out independently at every decision ("random missing")."""

    name: str = "random_missing"
    rate: float = 0.125
    detector: DetectorConfig | None = None

    robustlight_divisor: ClassVar[float | None] = None

    def noise_std(self) -> float:
        """0: a failure adds no noise (RePaint fills what it removes)."""
        return 0.0


@attack_option("pgd")
@dataclass
class WhiteBoxPGDConfig:
    """``pgd``: white-box PGD on the controller's clean choice through the defense (BPDA, EOT), |delta| <= scale."""

    name: str = "pgd"
    scale: float = 4.0
    """Radius of the l-infinity ball."""
    steps: int = 20
    """Gradient steps per decision."""
    step_size: float | None = None
    """Size of a signed step; None: 2.5 * scale / steps."""
    random_start: bool = True
    """Start from a uniform draw inside the ball (false: from the received state)."""
    eot: int = 1
    """Draws of the defense's sampler noise averaged per step (> 1 against a random defense: eta > 0, RePaint)."""
    loss: str = "margin"
    """margin (best other action's value minus the clean choice's), ce (cross-entropy) or minq."""
    per_intersection: bool = True
    """Best iterate per intersection (true) or one for the whole network (false)."""
    sparse: int = 0
    """At most this many elements per intersection perturbed, the largest steps kept (0: every element). Below
    half of an intersection's elements the blind noise estimate (a median of the changes) does not see it."""
    through_defense: bool = True
    """Differentiate through the defense when there is one (false: the controller alone, defense-unaware)."""

    robustlight_divisor: ClassVar[float | None] = 0.05
    choices: ClassVar[dict[str, tuple]] = {"loss": PGD_LOSSES}

    def noise_std(self) -> float:
        """The scale: the corruptions of an l-inf attack sit on or near the ball's vertices."""
        return float(self.scale)


@attack_option("bias")
@dataclass
class ConstantBiasConfig:
    """``bias``: sign * scale on every existing sensor channel of the chosen features."""

    name: str = "bias"
    scale: float = 4.0
    """Size of the bias in sensor units."""
    sign: int = 1
    """1: every reading too high; -1: too low."""
    features: list[int] | None = None
    """Indices of the biased features (None: all; [1] is running in the default layout)."""

    robustlight_divisor: ClassVar[float | None] = 0.05

    def noise_std(self) -> float:
        """The scale: the corruptions of an l-inf attack sit on or near the ball's vertices."""
        return float(self.scale)


@attack_option("phase_aware")
@dataclass
class PhaseAwareConfig:
    """``phase_aware``: +scale on a target phase's lanes, -scale elsewhere."""

    name: str = "phase_aware"
    scale: float = 4.0
    """Size of the pattern in sensor units."""
    pattern: str = "hold"
    """hold: target the phase in force (the controller keeps it); avoid: the reverse on the controller's clean choice."""
    features: list[int] | None = None
    """Indices of the features the pattern is put on (None: all)."""

    robustlight_divisor: ClassVar[float | None] = 0.05
    choices: ClassVar[dict[str, tuple]] = {"pattern": PHASE_PATTERNS}

    def noise_std(self) -> float:
        """The scale: the corruptions of an l-inf attack sit on or near the ball's vertices."""
        return float(self.scale)


@attack_option("history_poison")
@dataclass
class HistoryPoisoningConfig:
    """``history_poison``: a budget ramped over decisions, spent to pull the defense's recovered history off the truth."""

    name: str = "history_poison"
    scale: float = 4.0
    """Radius of the l-infinity ball once the ramp is over."""
    method: str = "drift"
    """drift (a bias ramping up) or lookahead (PGD on the deviation of the state entering the history)."""
    ramp_decisions: int = 8
    """Decisions the budget takes to reach scale (it grows by scale / ramp_decisions per decision)."""
    sign: int = 1
    """drift: 1 (readings drift up) or -1 (down)."""
    features: list[int] | None = None
    """drift: indices of the drifted features (None: all)."""
    steps: int = 10
    """lookahead: gradient steps per decision."""
    step_size: float | None = None
    """lookahead: size of a signed step; None: 2.5 * budget / steps."""
    random_start: bool = True
    """lookahead: start from a uniform draw inside the ball."""
    eot: int = 1
    """lookahead: draws of the defense's sampler noise averaged per step."""

    robustlight_divisor: ClassVar[float | None] = 0.05
    choices: ClassVar[dict[str, tuple]] = {"method": POISON_METHODS}

    def noise_std(self) -> float:
        """The scale: the corruptions of an l-inf attack sit on or near the ball's vertices."""
        return float(self.scale)


@attack_option("gain")
@dataclass
class GainAttackConfig:
    """``gain``: every existing reading multiplied by ``gain`` (a detector that over- or under-counts)."""

    name: str = "gain"
    gain: float = 1.5
    """Factor on every reading (1: none; 0: every sensor reads zero; 2: each reports twice what it sees)."""
    features: list[int] | None = None
    """Indices of the features it is put on (None: all)."""

    def noise_std(self) -> float:
        """0: a gain is no zero-mean noise that denoising could average out."""
        return 0.0


@attack_option("loop_tamper")
@dataclass
class LoopTamperConfig:
    """``loop_tamper``: the stop-bar loop of every road with loops at both ends counts ``scale`` vehicles too many
    per decision (the lane sensors are untouched): an attack on the conservation anchor, not on the controller."""

    name: str = "loop_tamper"
    scale: float = 2.0
    """Vehicles added to each such road's stop-bar count per decision (>= 0)."""

    reads_road_flows: ClassVar[bool] = True
    """It tampers with the loops: the env must count road flows (``run_episode`` reads this)."""

    def noise_std(self) -> float:
        """0: the readings the controller gets are not touched."""
        return 0.0


@attack_option("evade")
@dataclass
class EvasionAttackConfig:
    """``evade``: an attack that knows the defense's settings and keeps its detectors quiet (docs/adaptive_attacks.md).

    Every proposal (``method``) is cut to the envelope of the defense's checks: within the trust radius and the
    sanity bounds, within ``margin`` x the consistency threshold of the attacker's own forecast, the blind noise
    estimate at most ``margin`` x the quiet level, each approach's vehicles within the loops' count plus
    ``margin`` x the tolerance and above the loops' floor less ``margin`` x its tolerance, and no channel made to
    read all zero."""

    name: str = "evade"
    scale: float = 4.0
    """Radius of the l-infinity ball."""
    method: str = "pgd"
    """pgd (signed gradient through the defense, each iterate cut to the envelope), query (random vertices cut to
    it, the best through the defense), or hold (the phase-aware hold pattern cut to it, no queries)."""
    checks: list[str] | None = None
    """The detectors it stays inside (None: every one the defense has; a check the defense lacks is ignored)."""
    margin: float = 0.9
    """Share of each threshold it uses (0, 1]: room for the defense's draws and the attacker's own forecast error."""
    sparse: int = 0
    """At most this many elements per intersection perturbed (0: every element)."""
    steps: int = 10
    """pgd: gradient steps per decision."""
    eot: int = 1
    """pgd: draws of the defense's sampler noise averaged per step."""
    queries: int = 32
    """query: candidates per decision."""

    robustlight_divisor: ClassVar[float | None] = 0.05
    choices: ClassVar[dict[str, tuple]] = {"method": EVADE_METHODS}

    def noise_std(self) -> float:
        """The scale: the oracle noise level of an l-inf attack (the attack keeps the blind estimate below it)."""
        return float(self.scale)


# The other options of the attack group: presets of the configs above.
ATTACK_OPTIONS["uniform"] = lambda: NoiseAttackConfig(name="uniform")
ATTACK_OPTIONS["minq"] = lambda: PolicyAwareAttackConfig(name="minq")
ATTACK_OPTIONS["mask_50"] = lambda: SensorFailureConfig(directions=["W", "E"])
ATTACK_OPTIONS["history_lookahead"] = lambda: HistoryPoisoningConfig(method="lookahead")


# ----------------------------------------------------------------------------- defenses
@defense_option("none")
@dataclass
class NoDefenseConfig:
    """No defense: the controller sees what the sensors (or the attacker) deliver."""

    name: str = "none"


@defense_option("last_value")
@dataclass
class LastValueConfig:
    """Baseline: untrusted channels hold their last trusted value."""

    name: str = "last_value"
    sanity: Any = True
    """Flag impossible readings as failed sensors first: true (non-finite and absurd ones), false (no check),
    or a list of the physical checks besides the finite one (negative, over_capacity, absurd)."""


@defense_option("kalman")
@dataclass
class KalmanConfig:
    """Baseline: a scalar Kalman filter per channel (random walk)."""

    name: str = "kalman"
    model: str = "jinan_2"
    """Recovery checkpoint whose training data gives the process variance (city or path)."""
    noise_std: Any = "from_attack"
    """from_attack (oracle: the attack's noise std) or a number."""
    sanity: Any = True
    """Flag impossible readings as failed sensors first: true (non-finite and absurd ones), false (no check),
    or a list of the physical checks besides the finite one (negative, over_capacity, absurd)."""


@defense_option("mdrc_paper")
@dataclass
class MDRCConfig:
    """MDRC state recovery in front of the controller; at these defaults, the paper's MDRC (``defense=mdrc_paper``).

    The defaults are the paper's settings, which use oracle knowledge: the attack's noise level
    (``noise_std: from_attack``) and, for failed sensors, a perfect detector. They are also what a
    stored record's left-out options mean, so every record keeps its key. ``defense=mdrc`` is the
    deployable defense instead, the same dataclass with :data:`DEPLOYED_MDRC` set
    (docs/hardening.md, "The default: what a deployment runs").
    """

    name: str = "mdrc"
    model: str = "jinan_2"
    """A shipped model's training city (diffusion/checkpoints/mdrc__<city>.pt) or a path."""
    noise_std: Any = "from_attack"
    """from_attack (oracle), estimate (blind, every step) or a number."""
    mode: str = "auto"
    """auto: inpaint untrusted channels, denoise unless noise_std is 0; or denoise, inpaint, both."""
    steps: int = 4
    """Strided DDIM steps of the partial denoising."""
    repaint_steps: int = 10
    """Strided reverse steps of RePaint, from T."""
    resamples: int = 2
    """RePaint's U."""
    eta: float = 0.0
    """0: deterministic DDIM."""
    repaint_eta: float = 1.0
    """Stochasticity of RePaint's reverse steps."""
    ensemble: int = 1
    """Samples averaged per recovery (batched)."""
    when: str = "always"
    """always, or flagged: only intersections whose sensor mask flags a channel."""
    quiet: Any = "auto"
    """Blind (noise_std: estimate): intersections estimated at most this noisy (sensor units) are left as
    received; auto: 1.5 when estimating, else 0."""
    noise_window: Any = "auto"
    """Blind: decisions pooled into each intersection's noise estimate; auto: 4 when estimating, else 1."""
    quiet_tail: float = 0.0
    """Blind: the 75th and 90th percentiles of the changes are tested too, pooled like the median: an intersection
    where either estimates more than this (sensor units) is denoised at the largest estimate, whatever its median
    says (docs/hardening.md, "A test with no half to hide in"); 0: off, the median alone."""
    phase_test: float = 0.0
    """The phase test (mdrc_rl.transforms.phase_pattern): where what the recovery removed from an intersection's
    reading fits a pattern along a phase of amplitude above this (sensor units), that pattern (capped at the trust
    radius) is taken out of the reading, the recovery runs again on the rest and the trust box is centred there
    (docs/hardening.md, "The phase test"); 0: off."""
    offset_test: float = 0.0
    """The offset test (mdrc_rl.transforms.phase_pattern): where what the recovery removed has a common offset on a
    feature above this (sensor units) that every channel agrees with (t > 6), it is taken out of the reading with
    the phase pattern, and the reading recovered again (docs/hardening.md, "The offset test"); 0: off."""
    phase_level: str = "pooled"
    """The blind level of the phase test's second recovery: pooled (with the episode's last decisions, as the first
    recovery's) or own (the reading less the pattern, this decision alone, as the offset test's)."""
    bound: str = "training"
    """training: x_0 estimates bounded at 1.5 x the largest training value; observation: lifted to each
    element's received magnitude + 3 noise stds (a jam is not cut)."""
    stuck_zero: float = 0.0
    """Consistency check for failures a detector missed: a channel reading exactly 0 in every feature while its
    last recovered state held at least this much is inpainted; 0: off."""
    consistency: float = 0.0
    """Hardening: a channel whose reading differs from the model's forecast from the recovered history by more
    than this (sensor units) is inpainted; 0: off."""
    inconsistent: str = "boxed"
    """With consistency: a flagged channel is boxed (inpainted, then held within trust_radius of its reading) or
    dropped (inpainted like a failed sensor, not held to its reading)."""
    consistency_share: float = 0.0
    """With consistency: an intersection with at least this share of its channels flagged is taken as failed whole
    (inpainted, not held to its readings); 0: off."""
    trust_radius: float = 0.0
    """Hardening: recovered channels stay within this distance (sensor units) of what a working sensor
    delivered (the l-inf budget defended against); 0: off."""
    warm_start: str = "received"
    """The history at an episode's first decision: received (copies of the first observation) or empty."""
    conservation: float = 0.0
    """Hardening: read the loops at both ends of every road (the env counts road flows): an approach reading 0
    while its loops count busy traffic is inpainted, and the recovered vehicles of each approach are cut to the
    loops' count plus this tolerance (vehicles); roads without an upstream loop are left alone; 0: off."""
    conservation_spread: bool = False
    """With conservation: where the box cut every anchored approach of an intersection, its border approaches (no
    upstream loop) are lowered by the least of those cuts, so that a reading lifted everywhere is not left lifted
    only where no loop sees it (docs/hardening.md, "The box spread to the border"); false: the anchored ones alone."""
    silent_window: int = 0
    """Hardening: read the stop-bar loops (the env counts road flows): an approach, border ones included, reading 0
    everywhere for this many decisions while at least 8 vehicles crossed its stop bars is a failed sensor
    (inpainted); 0: off."""
    floor: float = 0.0
    """Hardening: read the loops (the env counts road flows): each anchored approach's recovered vehicles are raised
    to at least what its loops say it has held for 60 s, less this tolerance (vehicles), within the trust box: the
    lower anchor against a deflated approach (docs/hardening.md, "A lower anchor"); 0: off."""
    sampler: str = "ddim"
    """ddim (strided, the paper's) or ddpm (ancestral, every step: the slow sampler of the ablation)."""
    start_step: Any = None
    """A fixed start step k of the partial denoising for every intersection; None: from the noise std."""
    sanity: Any = True
    """Flag impossible readings as failed sensors first: true (non-finite and absurd ones), false (no check),
    or a list of the physical checks besides the finite one (negative, over_capacity, absurd)."""

    choices: ClassVar[dict[str, tuple]] = {"mode": RECOVERY_MODES, "when": RECOVERY_WHEN, "bound": BOUNDS,
                                           "inconsistent": INCONSISTENT, "warm_start": WARM_STARTS, "sampler": SAMPLERS,
                                           "phase_level": PHASE_LEVELS}  # fmt: skip


#: What ``defense=mdrc`` changes from the paper's MDRC (issue 26, docs/hardening.md, "The default: what a
#: deployment runs"): blind (the noise level estimated, never the attack's), the empty warm start, every
#: delivered element recovered to within the defended l-inf budget of its reading, and the three uses of the
#: road loops (the conservation box, the stop-bar silence check and the conservation floor, the lower anchor),
#: which need nothing a deployment lacks; and a randomized recovery (``eta`` 1: every DDIM step draws fresh
#: noise) on the T = 150 model, where the reading weighs 13% of the start point instead of 31%
#: (docs/hardening.md, "Randomized on the T = 150 model"), and the phase test: a pattern along a phase in what
#: the recovery removed is taken out of the reading and the reading recovered again (docs/hardening.md, "The phase
#: test"), and the offset test: a common offset there is taken out the same way and the rest recovered at its own
#: level (docs/hardening.md, "The offset test"), the phase test's second recovery at its own level too, and the
#: conservation box's cut spread to the border approaches of an intersection whose anchored ones were all cut
#: (docs/hardening.md, "The phase test at its own level, and the box spread to the border"). Every older default
#: is a spec that names what it keeps, so that its records keep their keys: :data:`DEFAULT_BEFORE_OWN_LEVEL`
#: (session 27's), :data:`DEFAULT_BEFORE_OFFSET_TEST` (session 26's), :data:`DEFAULT_BEFORE_PHASE_TEST` (session
#: 25's) and :data:`DEFAULT_BEFORE_RANDOMIZED` (session 24's).
DEPLOYED_MDRC: dict[str, Any] = {"model": "jinan_2_T150", "noise_std": "estimate", "eta": 1.0, "warm_start": "empty",
                                 "trust_radius": 4.0, "conservation": 2.0, "silent_window": 6, "floor": 3.0,
                                 "quiet_tail": 2.5, "phase_test": 2.0, "offset_test": 1.0, "phase_level": "own",
                                 "conservation_spread": True}  # fmt: skip
#: What the older defaults had of the two changes of session 28 (the phase test's second recovery pooled, the
#: box cut on the anchored approaches alone).
_BEFORE_OWN_LEVEL = "phase_level=pooled,conservation_spread=false"
#: The spec of the default as it was before the randomized recovery on the T = 150 model (session 24's default).
DEFAULT_BEFORE_RANDOMIZED = f"mdrc:model=jinan_2,eta=0.0,phase_test=0.0,offset_test=0.0,{_BEFORE_OWN_LEVEL}"
#: The spec of the default as it was before the phase test (session 25's default).
DEFAULT_BEFORE_PHASE_TEST = f"mdrc:phase_test=0.0,offset_test=0.0,{_BEFORE_OWN_LEVEL}"
#: The spec of the default as it was before the offset test (session 26's default).
DEFAULT_BEFORE_OFFSET_TEST = f"mdrc:offset_test=0.0,{_BEFORE_OWN_LEVEL}"
#: The spec of the default as it was before the phase test's own level and the box spread (session 27's default).
DEFAULT_BEFORE_OWN_LEVEL = f"mdrc:{_BEFORE_OWN_LEVEL}"


def deployed_mdrc() -> MDRCConfig:
    """The ``mdrc`` option of the defense group: MDRC as a deployment runs it (:data:`DEPLOYED_MDRC`).

    Examples:
        >>> cfg = deployed_mdrc()
        >>> cfg.name, cfg.model, cfg.noise_std, cfg.eta, cfg.trust_radius, MDRCConfig().noise_std
        ('mdrc', 'jinan_2_T150', 'estimate', 1.0, 4.0, 'from_attack')
    """
    return MDRCConfig(**DEPLOYED_MDRC)


DEFENSE_OPTIONS["mdrc"] = deployed_mdrc


@defense_option("ddim_target")
@dataclass
class DDIMTargetConfig(MDRCConfig):
    """Ablation: MDRC's sampler on a model trained on the target city only (no meta-learning)."""

    name: str = "ddim_target"
    model: Any = None
    """Checkpoint trained on the target city (mdrc train-recovery --method ddim_target --scenario S)."""


@defense_option("mdrc_ddpm")
@dataclass
class MDRCDDPMConfig(MDRCConfig):
    """Ablation: MDRC's model with a DDPM sampler (every step from the start step, and DDPM RePaint)."""

    name: str = "mdrc_ddpm"
    sampler: str = "ddpm"


@defense_option("robustlight")
@dataclass
class RobustLightConfig:
    """Baseline RobustLight: a model of the target city only, DDPM partial denoising from a depth chosen
    from the attack, averaged over repeated copies; DDPM RePaint for failed sensors (an oracle setting: the
    depth needs the attack's type and scale)."""

    name: str = "robustlight"
    model: Any = None
    """Checkpoint trained on the target city (mdrc train-recovery --method robustlight --scenario S)."""
    repeats: int = 50
    """Copies denoised and averaged per recovery (50 in the published code)."""
    depth: Any = "rule"
    """rule: k = int((s + 0.02) / 0.04) for Gaussian / uniform noise of scale s, int((s + 0.02) / 0.05) for
    MAD / MinQ (and the other l-inf attacks); or a fixed step."""
    resamples: int = 1
    """RePaint's U (DDPM RePaint over every step from T)."""
    sanity: Any = True
    """Flag impossible readings as failed sensors first (see mdrc)."""


@defense_option("dmbp")
@dataclass
class DMBPConfig:
    """Baseline DMBP: a diffusion state predictor trained offline on the target city (non-Markovian loss),
    DDPM partial denoising from the noise level's step, DDPM RePaint for failed sensors."""

    name: str = "dmbp"
    model: Any = None
    """Checkpoint trained on the target city (mdrc train-recovery --method dmbp --scenario S)."""
    noise_std: Any = "from_attack"
    """from_attack (oracle), estimate (blind) or a number: the start step's noise level."""
    resamples: int = 1
    """RePaint's U (DDPM RePaint over every step from T)."""
    sanity: Any = True
    """Flag impossible readings as failed sensors first (see mdrc)."""


@defense_option("zero_fill")
@dataclass
class ZeroFillConfig:
    """Baseline: untrusted channels read 0 (zero-fill, named as such)."""

    name: str = "zero_fill"
    sanity: Any = True
    """Flag impossible readings as failed sensors first (see last_value)."""


@defense_option("interp")
@dataclass
class InterpConfig:
    """Baseline: a failed channel is its last trusted value moved by the change in what the upstream
    intersection sends into its approach (temporal interpolation from the neighbours' upstream flows)."""

    name: str = "interp"
    sanity: Any = True
    """Flag impossible readings as failed sensors first (see last_value)."""


# ``hold`` is ``last_value`` by another name (the same config, so the same records).
DEFENSE_OPTIONS["hold"] = LastValueConfig
