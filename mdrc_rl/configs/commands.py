"""One config per ``mdrc`` command, as dataclasses (the defaults of every setting).

A command's config names its groups in ``defaults`` (scenario, controller, attack, defense,
experiment) and holds its own settings; ``mdrc <command> key=value`` changes any of them
and an unknown key is an error. The report grids are experiments
(``mdrc_rl/configs/experiment/<name>.yaml``) that set a report's lists.

The training commands extend the trainers' own config dataclasses, so a training default
is written once (:class:`~mdrc_rl.trainers.controller_dqn.ControllerTrainConfig`,
:class:`~mdrc_rl.trainers.recovery_trainer.RecoveryTrainConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

from mdrc_rl.configs.groups import ControllerConfig, EnvConfig, ScenarioConfig

STORE = "docs/results/store"


def _defaults(*groups) -> Any:
    # `_self_` first: a group option (an experiment's lists) overrides the dataclass's own
    # defaults, and the command line overrides both.
    return field(default_factory=lambda: ["_self_", *({g: o} for g, o in groups)])


@dataclass
class ScenariosCommand:
    """``mdrc scenarios``: list the bundled scenarios, or inspect one's signals."""

    inspect: str | None = None
    """A scenario whose signals to print: each one's movement channels, lanes and phases."""


@dataclass
class _EpisodesCommand:
    """What every command that runs episodes shares: a scenario, attack and defense, env, progress."""

    scenario: ScenarioConfig = MISSING
    attack: Any = MISSING
    defense: Any = MISSING
    env: EnvConfig = field(default_factory=EnvConfig)
    progress: bool = True
    """Show a progress bar."""


@dataclass
class SimulateCommand(_EpisodesCommand):
    """``mdrc simulate``: one closed-loop episode, metrics printed (and written to ``out``)."""

    defaults: list[Any] = _defaults(("scenario", "jinan_1"), ("controller", "advanced_max_pressure"),
                                    ("attack", "none"), ("defense", "none"))  # fmt: skip
    controller: ControllerConfig = MISSING
    seed: int = 0
    """SUMO seed; the attack's and the defense's draws are seeded with it too."""
    out: str | None = None
    """Write the metrics as JSON here (None: print only)."""


@dataclass
class CompareCommand(_EpisodesCommand):
    """``mdrc compare``: several controllers and seeds, one table."""

    defaults: list[Any] = _defaults(("scenario", "jinan_1"), ("attack", "none"), ("defense", "none"))
    controllers: list[str] = field(default_factory=lambda: ["advanced_max_pressure", "fixed_time"])
    seeds: list[int] = field(default_factory=lambda: [0])
    out: str | None = None
    """Write every run's metrics as a JSON list here."""


@dataclass
class _ReportCommand:
    """What every report shares: env settings, the result store, the report file, progress."""

    env: EnvConfig = field(default_factory=EnvConfig)
    store: str = STORE
    """The result store's directory."""
    report: str = MISSING
    """The Markdown report written."""
    progress: bool = True


@dataclass
class BaselinesCommand(_ReportCommand):
    """``mdrc baselines``: rule-based controllers on many scenarios (resumable, through the store)."""

    defaults: list[Any] = _defaults(("experiment", "baselines"))
    scenarios: list[str] = MISSING
    controllers: list[str] = MISSING
    seeds: list[int] = MISSING
    large: list[str] = field(default_factory=list)
    """Scenarios run with ``seeds_large`` only (196 intersections, minutes per episode)."""
    seeds_large: list[int] = field(default_factory=lambda: [0])
    report: str = "docs/results/baselines.md"


@dataclass
class ControllersReportCommand(_ReportCommand):
    """``mdrc controllers-report``: evaluate the shipped controllers, learning curves as PNG."""

    defaults: list[Any] = _defaults(("experiment", "controllers"))
    seeds: list[int] = MISSING
    reference: list[str] = MISSING
    """Rule-based controllers evaluated beside the learned ones."""
    figures_dir: str = "docs/results/figures"
    report: str = "docs/results/controllers.md"


@dataclass
class AttacksReportCommand(_ReportCommand):
    """``mdrc attacks-report``: controllers under every attack, no defense."""

    defaults: list[Any] = _defaults(("experiment", "attacks"))
    scenarios: list[str] = MISSING
    controllers: list[str] = MISSING
    attacks: list[str] = MISSING
    """Attack specs: an option of the attack group with changes, ``name:key=value,key=value``."""
    seeds: list[int] = MISSING
    figures_dir: str = "docs/results/figures"
    report: str = "docs/results/attacks.md"
    render_only: bool = False
    """Write the report from the records so far; run nothing."""


@dataclass
class RecoveryReportCommand(_ReportCommand):
    """``mdrc recovery-report``: recovery fidelity and closed-loop ATT with a defense."""

    defaults: list[Any] = _defaults(("experiment", "recovery"))
    scenarios: list[str] = MISSING
    attacks: list[str] = MISSING
    """Attack specs of the fidelity tables and the closed loop."""
    closed_loop_attacks: list[str] = MISSING
    """Attack specs run in closed loop only (policy-aware ones query a live controller)."""
    defenses: dict[str, str] = MISSING
    """Fidelity columns: label -> defense spec (``name:key=value,...`` of the defense group)."""
    closed_loop_defense: str = MISSING
    """The defense spec in front of the controllers in closed loop."""
    controllers: list[str] = MISSING
    seeds: list[int] = MISSING
    recording_controller: str = "advanced_max_pressure"
    """Controller of the clean recorded episode the fidelity runs replay."""
    recording_seed: int = 0
    fidelity_only: bool = False
    """Skip the closed-loop episodes."""
    report: str = "docs/results/recovery.md"


@dataclass
class AnyCityReportCommand(_ReportCommand):
    """``mdrc any-city-report``: controllers, attacks and MDRC on cities given by their SUMO files."""

    defaults: list[Any] = _defaults(("experiment", "any_city"))
    cities: list[str] = MISSING
    """Cities by file (``.sumocfg``); ``${sumo_rl:nets/...}`` is a file of the installed sumo-rl."""
    controllers: list[str] = MISSING
    """Clean runs: ``name`` or ``name:transfer_from=<city>`` (a learned one, zero-shot)."""
    attack_controllers: list[str] = MISSING
    """Controllers run under every attack, undefended and with ``defense``."""
    attacks: list[str] = MISSING
    defense: str = MISSING
    """A defense spec of the defense group (``name:key=value,...``)."""
    seeds: list[int] = MISSING
    seed_check: dict[str, Any] = field(default_factory=dict)
    """Optional {city, seeds, attacks}: one city's attack-controller cells on more seeds, undefended and with each
    closed-loop defense, with blind - oracle seed by seed (a section of its own); empty: none."""
    figures_dir: str = "docs/results/figures"
    report: str = "docs/results/any_city.md"
    render_only: bool = False
    """Write the report from the records so far; run nothing."""


@dataclass
class MetaReportCommand(_ReportCommand):
    """``mdrc meta-report``: leave one network out; Reptile vs pooled vs single-source vs target, zero- and few-shot."""

    defaults: list[Any] = _defaults(("experiment", "meta"))
    held_out: dict[str, Any] = MISSING
    """Name -> {target: a city, sources: cities of other networks}."""
    only: list[str] = field(default_factory=list)
    """Run only these held-out entries (the others render from the store); empty: all."""
    fidelity_attacks: list[str] = MISSING
    """Attack specs of the offline fidelity tables (no policy-aware ones: they need a live controller)."""
    attacks: list[str] = MISSING
    """Attack specs of the closed loop."""
    controllers: list[str] = MISSING
    seeds: list[int] = MISSING
    """Evaluation seeds (never used for training or few-shot data)."""
    closed_loop_models: list[str] = MISSING
    """Model labels run in closed loop (single-source, reptile, pooled, target, few-shot K from reptile|pooled|scratch)."""
    shots: list[int] = MISSING
    """K of the few-shot models."""
    single_source: str = "jinan_2"
    """The shipped single-city model compared with."""
    source_seed: int = 0
    """Seed of the sources' recorded episodes."""
    data_seed: int = 100
    """Seed of the target's episode for the target-trained model and the few-shot samples."""
    meta_epochs: int = 25
    target_epochs: int = 90
    fewshot_steps: int = 300
    model_store: str = "runs/store"
    """Where the trained models are kept (artefacts keyed by their training)."""
    figures_dir: str = "docs/results/figures"
    report: str = "docs/results/meta.md"
    render_only: bool = False


@dataclass
class MetaDataReportCommand(_ReportCommand):
    """``mdrc meta-data-report``: light vs wide source data, shared vs per-city scaling, on held-out networks."""

    defaults: list[Any] = _defaults(("experiment", "meta_data"))
    held_out: dict[str, Any] = MISSING
    """Name -> {target: a city, sources: cities of other networks}."""
    methods: list[str] = MISSING
    """Meta-trainers compared (pooled, reptile)."""
    wide_episodes: list[Any] = MISSING
    """The episodes of each source's wide buffer: {controller, seed, epsilon?, attack?}."""
    fidelity_attacks: list[str] = MISSING
    recorded_by: list[str] = MISSING
    """Controllers whose replayed target episode (seed 0) the fidelity is measured on."""
    attacks: list[str] = MISSING
    """Attack specs of the closed loop."""
    controllers: list[str] = MISSING
    seeds: list[int] = MISSING
    """Evaluation seeds (never used for training data or the per-city rescaling)."""
    source_seed: int = 0
    data_seed: int = 100
    """Seed of the target episode whose first ``samples`` decisions rescale the per-city models."""
    samples: int = 100
    meta_epochs: int = 25
    wide_meta_epochs: list[int] = field(default_factory=lambda: [6, 25])
    """Meta-epochs of the wide models, one model each (4 episodes per city: 6 spends about the light
    models' gradient steps, 25 their meta-epochs)."""
    buffers_root: str = "runs/buffers_cov"
    model_store: str = "runs/store"
    report: str = "docs/results/meta_data.md"
    render_only: bool = False


@dataclass
class BlindReportCommand(_ReportCommand):
    """``mdrc blind-report``: MDRC with an estimated noise level and imperfect detectors, beside the oracle."""

    defaults: list[Any] = _defaults(("experiment", "blind"))
    scenarios: list[str] = MISSING
    controllers: list[str] = MISSING
    seeds: list[int] = MISSING
    attacks: list[Any] = MISSING
    """Attack specs (or mappings) of the closed loop, run undefended and with every defense."""
    defenses: dict[str, Any] = MISSING
    """Column label -> defense spec."""
    detector_attacks: list[Any] = MISSING
    """Failure attacks (mappings) seen through an imperfect detector: ``{name: sensor_failure, directions: [W, E], detector: {recall: 0.8, precision: 1.0}}``."""
    detector_defenses: dict[str, Any] = MISSING
    """Column label (one of ``defenses``) -> the defense run under ``detector_attacks``."""
    fixed_level_defense: str = "mdrc:noise_std=3.5"
    """Run on clean traffic only: MDRC told a fixed noise level when no attack is on (empty: none)."""
    ratio_targets: dict[str, float] = field(default_factory=dict)
    """Attack spec -> the largest ATT / clean allowed with the defenses (a table of met / missed)."""
    check_defense: str = ""
    """A blind defense with a consistency check, run on ``check_attacks`` beside the plain blind one; empty: none."""
    check_attacks: list[Any] = field(default_factory=list)
    few_cells: list[Any] = field(default_factory=list)
    """Defenses run on a few cells only (their cost): mappings ``{label, defense, attacks, against, scenarios}``,
    each a table of ``defense`` under ``attacks`` beside the ``against`` column of ``defenses`` on the same
    cells (``against`` and ``scenarios``, a subset of the report's, optional)."""
    residual_recordings: list[str] = field(default_factory=list)
    """``<scenario>__<controller>`` recordings of the store (seed 0): how far clean readings are from the
    model's forecast and from the last value (what a temporal check must tell an attack from); empty: none."""
    jam_recorded_by: str = ""
    """A controller whose replayed (seed 0) episode jams: fidelity of every defense there; empty: none."""
    jam_attacks: list[str] = field(default_factory=lambda: ["none", "gaussian:scale=3.5"])
    title: str = "MDRC blind: no oracle noise level, no perfect detector"
    intro: list[str] = field(default_factory=list)
    """Lines of text under the title."""
    experiment_name: str = "blind"
    oracle_label: str = "MDRC oracle"
    blind_label: str = "MDRC blind"
    calibration_controller: str = "advanced_max_pressure"
    """The estimate's calibration uses the store's recordings of this controller (seed 0)."""
    report: str = "docs/results/blind.md"
    render_only: bool = False


@dataclass
class DemoCommand:
    """``mdrc demo``: collect, meta-train, adapt few-shot and defend a road network no model saw."""

    env: EnvConfig = field(default_factory=EnvConfig)
    sources: list[str] = field(default_factory=lambda: ["jinan_1", "jinan_2", "cologne8"])
    """Source cities (two networks: JiNan and Cologne)."""
    target: str = "hangzhou_1"
    """The unseen city (another network)."""
    source_seed: int = 0
    """Seed of the sources' collected episodes."""
    data_seed: int = 100
    """Seed of the target episode the few-shot samples come from."""
    seed: int = 0
    """Seed of the closed-loop episodes (never used for data)."""
    samples: int = 100
    """K few-shot samples (decisions of the target city)."""
    fewshot_steps: int = 300
    meta_epochs: int = 10
    """Reptile meta-epochs (the paper's 25 are meta-report's; 10 keep the demo under five minutes)."""
    attacks: list[str] = field(default_factory=lambda: ["gaussian:scale=3.5", "mask_50"])
    workers: int = 2
    """Cities collected at once (one process each)."""
    buffers: str = "runs/buffers"
    store: str = STORE
    model_store: str = "runs/store"
    out_dir: str = "docs/results/demo"
    progress: bool = True


@dataclass
class DefenseDemoCommand(_EpisodesCommand):
    """``mdrc defense-demo``: clean / attacked / attacked + defense on traffic the model never saw."""

    defaults: list[Any] = _defaults(("scenario", "jinan_1"), ("controller", "advanced_max_pressure"),
                                    ("attack", "gaussian"), ("defense", "mdrc"))  # fmt: skip
    controller: ControllerConfig = MISSING
    seed: int = 0
    retrain: bool = False
    """Train the recovery model on the city ``defense.model`` names instead of loading the shipped one."""
    store: str = STORE
    out_dir: str = "docs/results/demo"


@dataclass
class CollectCommand:
    """``mdrc collect``: clean transitions of several cities, each into its own on-disk replay buffer."""

    defaults: list[Any] = _defaults(("controller", "advanced_max_pressure"))
    scenarios: list[str] = field(default_factory=lambda: ["jinan_1"])
    """Cities: bundled names or files (``.sumocfg``); each is collected in its own process."""
    controller: ControllerConfig = MISSING
    epsilon: float = 0.0
    """Probability that an intersection takes a random available phase at a decision."""
    seeds: list[int] = field(default_factory=lambda: [0])
    """One episode per seed and city (SUMO seed; attack and exploration draws too)."""
    attack_spec: str = "none"
    """An attack spec (``gaussian:scale=3.5``, an option of the attack group with changes): the
    controller acts on the attacked observation, the buffer keeps the clean states."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Env settings; ``env.features`` are the features stored."""
    workers: int = 2
    """Cities collected at the same time (one process each)."""
    backend: str = "process"
    """process (a local process pool) or ray (one Ray task per city; pip install 'mdrc_rl[ray]')."""
    root: str = "runs/buffers"
    """One buffer per city under root/<city>/."""
    progress: bool = True


def training_commands() -> dict[str, type]:
    """The training commands' configs (built on the trainers' dataclasses, imported here)."""
    from mdrc_rl.trainers.controller_dqn import ControllerTrainConfig
    from mdrc_rl.trainers.recovery_trainer import RecoveryTrainConfig

    @dataclass
    class TrainControllerCommand(ControllerTrainConfig):
        """``mdrc train-controller``: DQN training of a learned controller (the paper's settings)."""

        defaults: list[Any] = _defaults(("scenario", "jinan_1"), ("controller", "advanced_mplight"))
        scenario: Any = MISSING
        controller: Any = MISSING
        resume: bool = False
        """Continue the run in out_dir where it stopped."""
        ship: bool = False
        """Copy the result into the package's shipped checkpoints."""

    @dataclass
    class TrainRecoveryCommand(RecoveryTrainConfig):
        """``mdrc train-recovery``: single-city training of the MDRC denoiser."""

        defaults: list[Any] = _defaults(("scenario", "jinan_2"))
        scenario: Any = MISSING
        data: Any = None
        """A trajectory file to train on; None: collected (or reused from the store)."""
        name: Any = None
        """Run name; None: the scenario's name (``<method>__<scenario>`` for a baseline method)."""
        method: str = "mdrc"
        """mdrc, or a baseline trained on its target city only: ddim_target, robustlight, dmbp (the same denoiser,
        loss and schedule; they differ in how they sample, docs/defenses.md)."""
        collect_controller: str = "advanced_max_pressure"
        """Controller of the offline episodes."""
        collect_seeds: list[int] = field(default_factory=lambda: [0])
        """Seeds of the offline episodes (one episode each)."""
        store: str = "runs/store"
        """Where collected trajectories are kept, keyed by their settings."""
        resume: bool = False
        ship: bool = False

    from mdrc_rl.trainers.fewshot import FewShotConfig
    from mdrc_rl.trainers.reptile import ReptileConfig

    @dataclass
    class _CityData:
        """Where a city's data comes from when it is named (not given as a file or folder)."""

        buffers: str = "runs/buffers"
        """Folder of the city buffers (mdrc collect); a city's buffer is used when it exists."""
        store: str = "runs/store"
        """Else a clean recording of collect_controller, kept in this store."""
        collect_controller: str = "advanced_max_pressure"
        """Controller of those recordings."""

    @dataclass
    class MetaTrainCommand(_CityData, ReptileConfig):
        """``mdrc meta-train``: Reptile across source cities (the paper's settings)."""

        sources: list[str] = field(default_factory=list)
        """Source cities (bundled names or files) or their data (buffer folders, trajectory files)."""
        held_out: Any = None
        """A city (or its data) kept out, whose one-step fidelity is logged every meta-epoch."""
        collect_seeds: list[int] = field(default_factory=lambda: [0])
        """Seeds of the recordings of named cities without a buffer (one episode each)."""
        resume: bool = False
        """Continue the run in out_dir/name where it stopped."""
        ship: bool = False
        """Also write the model into the package as mdrc__<name>.pt (defense.model=<name>)."""

    @dataclass
    class FinetuneCommand(_CityData, FewShotConfig):
        """``mdrc finetune``: adapt a recovery model to a target city on K clean samples."""

        defaults: list[Any] = _defaults(("scenario", "jinan_1"))
        scenario: Any = MISSING
        model: str = "jinan_2"
        """The model to adapt: a shipped name (jinan_2, meta names) or a checkpoint file."""
        data: Any = None
        """Target data (buffer folder or trajectory file); None: a recording with data_seed."""
        data_seed: int = 100
        """Seed of the target episode the samples come from (never an evaluation seed)."""
        out: Any = None
        """The adapted model's file; None: out_dir/<model>__<city>__k<samples>.pt."""
        out_dir: str = "runs/finetune"
        progress: bool = True
        """Show progress bars (collecting target data)."""

    return {"train_controller": TrainControllerCommand, "train_recovery": TrainRecoveryCommand,
            "meta_train": MetaTrainCommand, "finetune": FinetuneCommand}  # fmt: skip


@dataclass
class DefensesReportCommand(_ReportCommand):
    """``mdrc defenses-report``: MDRC against RobustLight, DMBP, the ablations and classical estimators."""

    defaults: list[Any] = _defaults(("experiment", "defenses"))
    cities: list[str] = MISSING
    attacks: list[str] = MISSING
    """Attack specs of the fidelity tables and of the closed loop (the same cells)."""
    defenses: dict[str, str] = MISSING
    """Label -> defense spec; ``{target}``: the city's target-trained model, ``{meta}``: its Reptile model."""
    closed_loop: list[str] = MISSING
    """Labels of ``defenses`` run in closed loop (``none`` among them: the undefended column)."""
    controllers: list[str] = MISSING
    seeds: list[int] = MISSING
    """Evaluation seeds (never a training seed: the per-city models learn from ``data_seed``)."""
    meta_sources: dict[str, list[str]] = field(default_factory=dict)
    """City -> source cities of its Reptile model (other networks); a city without: no ``{meta}`` defenses."""
    recording_controller: str = "advanced_max_pressure"
    recording_seed: int = 0
    """The recorded clean episode the fidelity runs replay."""
    data_seed: int = 100
    """Seed of the city's episode the target-trained model learns from."""
    target_variants: dict[str, Any] = field(default_factory=dict)
    """Placeholder -> training settings changed from the target model's (e.g. ``target_T50: {diffusion_steps: 50}``)."""
    meta_variants: dict[str, Any] = field(default_factory=dict)
    """Placeholder -> Reptile settings changed from the meta model's (``meta_mu001: {meta_step: 0.01}``)."""
    target_epochs: int = 90
    source_seed: int = 0
    meta_epochs: int = 25
    model_store: str = "runs/store"
    bench: str = "docs/results/bench_defenses.md"
    """The latency table of benchmarks/bench_defenses.py included in the report."""
    fidelity_only: bool = False
    """Skip the closed-loop episodes (render what the store has)."""
    render_only: bool = False
    report: str = "docs/results/defenses.md"


COMMANDS: dict[str, type] = {
    "scenarios": ScenariosCommand,
    "any_city_report": AnyCityReportCommand,
    "meta_report": MetaReportCommand,
    "meta_data_report": MetaDataReportCommand,
    "blind_report": BlindReportCommand,
    "demo": DemoCommand,
    "simulate": SimulateCommand,
    "compare": CompareCommand,
    "baselines": BaselinesCommand,
    "controllers_report": ControllersReportCommand,
    "attacks_report": AttacksReportCommand,
    "recovery_report": RecoveryReportCommand,
    "defenses_report": DefensesReportCommand,
    "defense_demo": DefenseDemoCommand,
    "collect": CollectCommand,
}
