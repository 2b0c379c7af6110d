"""One config per ``mdrc`` command, as dataclasses (the defaults of every setting).

A command's config names its groups in ``defaults`` (scenario, controller, attack, defense,
experiment) and holds its own settings; ``mdrc <command> key=value`` changes any of them
and an unknown key is an error. The report grids are experiments
(``mdrc_rl/configs/experiment/<name>.yaml``) that set a report's lists.

The training commands extend the trainers' config dataclasses (:mod:`mdrc_rl.configs.training`),
so a training default is written once. The studies' commands are defined with their study
(:mod:`mdrc_rl.studies`), on :class:`ReportCommand` and :class:`EpisodesCommand`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

from mdrc_rl.configs.groups import DEPLOYED_MDRC, ControllerConfig, EnvConfig, ScenarioConfig
from mdrc_rl.configs.training import (
    ControllerTrainConfig,
    FewShotConfig,
    RecoveryTrainConfig,
    ReptileConfig,
)

STORE = "docs/results/store"


@dataclass(frozen=True)
class Command:
    """One ``mdrc`` command: its name, its config dataclass and what runs it.

    ``mdrc`` builds the command's flags from the config's fields (``seeds: list[int]`` is
    ``--seeds 0 1 2``, ``render_only: bool = False`` is ``--render-only``, ``progress`` is
    ``--quiet``) and its help from the docstrings; ``flags`` adds shorthands for keys the
    fields do not name (``{"--scale": "attack.scale"}``).

    ``run(cfg, command_line)`` returns what is printed: text, or a dict printed as JSON.
    A :class:`Report` writes that text to ``cfg.report`` too.
    """

    name: str
    """As typed: ``meta-report``; its config is registered as ``meta_report``."""
    config: type
    """The config dataclass (defaults, types, docstrings)."""
    run: Callable[[Any, str], Any]
    """``run(cfg, command_line)``: what to print."""
    flags: Mapping[str, str] = field(default_factory=dict)
    """Extra flag -> the config key it sets."""

    @property
    def config_name(self) -> str:
        return self.name.replace("-", "_")


@dataclass(frozen=True)
class Report(Command):
    """A command whose ``run`` returns a Markdown page, written atomically to ``cfg.report``.

    Its config extends :class:`ReportCommand` (``store``, ``report``, ``env``, ``progress``)
    and, where it can render from the store alone, has ``render_only``. A report is one
    module of :mod:`mdrc_rl.studies` holding its config dataclass and ``COMMAND = Report(...)``,
    and one experiment YAML (``mdrc_rl/configs/experiment/<name>.yaml``) with its grid.
    """


def group_defaults(*groups) -> Any:
    # `_self_` first: a group option (an experiment's lists) overrides the dataclass's own
    # defaults, and the command line overrides both.
    return field(default_factory=lambda: ["_self_", *({g: o} for g, o in groups)])


@dataclass
class ScenariosCommand:
    """``mdrc scenarios``: list the bundled scenarios, or inspect one's signals."""

    inspect: str | None = None
    """A scenario whose signals to print: each one's movement channels, lanes and phases."""


@dataclass
class EpisodesCommand:
    """What every command that runs episodes shares: a scenario, attack and defense, env, progress."""

    scenario: ScenarioConfig = MISSING
    attack: Any = MISSING
    defense: Any = MISSING
    env: EnvConfig = field(default_factory=EnvConfig)
    progress: bool = True
    """Show a progress bar."""


@dataclass
class SimulateCommand(EpisodesCommand):
    """``mdrc simulate``: one closed-loop episode, metrics printed (and written to ``out``)."""

    defaults: list[Any] = group_defaults(("scenario", "jinan_1"), ("controller", "advanced_max_pressure"),
                                    ("attack", "none"), ("defense", "none"))  # fmt: skip
    controller: ControllerConfig = MISSING
    seed: int = 0
    """SUMO seed; the attack's and the defense's draws are seeded with it too."""
    out: str | None = None
    """Write the metrics as JSON here (None: print only)."""


@dataclass
class CompareCommand(EpisodesCommand):
    """``mdrc compare``: several controllers and seeds, one table."""

    defaults: list[Any] = group_defaults(("scenario", "jinan_1"), ("controller", "advanced_max_pressure"),
                                    ("attack", "none"), ("defense", "none"))  # fmt: skip
    controllers: list[str] = field(default_factory=lambda: ["advanced_max_pressure", "fixed_time"])
    """Controllers compared: names, or specs with their settings (``advanced_mplight:transfer_from=hangzhou_1``)."""
    controller: ControllerConfig = MISSING
    """Settings of the entries of ``controllers`` named ``controller.name`` that give none of their own
    (``controller=advanced_mplight controller.transfer_from=hangzhou_1``); settings no entry takes are an error."""
    seeds: list[int] = field(default_factory=lambda: [0])
    out: str | None = None
    """Write every run's metrics as a JSON list here."""


@dataclass
class ReportCommand:
    """What every report shares: env settings, the result store, the report file, progress."""

    env: EnvConfig = field(default_factory=EnvConfig)
    store: str = STORE
    """The result store's directory."""
    report: str = MISSING
    """The Markdown report written."""
    progress: bool = True
    backend: str = "local"
    """Where the missing episodes run (mdrc_rl.runs.runner): local (worker processes on this machine, one episode
    each at a time), ray (a local Ray instance, or the cluster RAY_ADDRESS names) or inline (this process, one after
    another: for debugging)."""
    workers: int = 0
    """Episodes at once with local or ray (0: this machine's CPUs)."""
    memory_mb: int = -1
    """Each worker's bound on private memory, MiB (-1: nine tenths of this machine's memory shared by the workers;
    0: no bound): a cell beyond it fails alone and is reported."""


@dataclass
class CollectCommand:
    """``mdrc collect``: clean transitions of several cities, each into its own on-disk replay buffer."""

    defaults: list[Any] = group_defaults(("scenario", "jinan_1"), ("controller", "advanced_max_pressure"), ("attack", "none"))
    scenario: ScenarioConfig = MISSING
    """The city collected when ``scenarios`` is empty: the scenario group, as ``mdrc simulate`` reads it."""
    scenarios: list[str] = field(default_factory=list)
    """Several cities, each in its own process: as ``scenario=<entry>`` reads it (a bundled name, a city's files, an
    option of $MDRC_CONFIG_PATH), with changes as a spec (``my_city:unmappable=skip``); empty: ``scenario``."""
    corpus: str | None = None
    """A folder of ``mdrc corpus``: every city of its corpus.json, signals it cannot map skipped (after ``scenarios``)."""
    controller: ControllerConfig = MISSING
    epsilon: float = 0.0
    """Probability that an intersection takes a random available phase at a decision."""
    seeds: list[int] = field(default_factory=lambda: [0])
    """One episode per seed and city (SUMO seed; attack and exploration draws too)."""
    attack: Any = MISSING
    """The attack group, as ``mdrc simulate`` reads it (``attack=gaussian attack.scale=3.5``): the
    controller acts on the attacked observation, the buffer keeps the clean states."""
    attack_spec: str = "none"
    """The attack as a spec instead (``--attack gaussian:scale=3.5``: the same attack); give one of the two."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Env settings; ``env.features`` are the features stored."""
    workers: int = 2
    """Cities collected at the same time (one process each)."""
    backend: str = "process"
    """process (a local process pool) or ray (one Ray task per city; pip install 'mdrc_rl[ray]')."""
    root: str = "runs/buffers"
    """One buffer per city under root/<city>/."""
    progress: bool = True


@dataclass
class CorpusCommand:
    """``mdrc corpus``: generate SUMO cities (grids, spiders, random networks) with SUMO's own tools, the same files for the same seed (docs/meta_learning.md).

    Each city is a folder with its ``.net.xml``, ``.rou.xml`` and ``.sumocfg``; ``corpus.json``
    lists every parameter, the files' sha256 and what the env made of each city's signals. The
    same seed gives the same files (docs/meta_learning.md, "The source corpus").
    """

    out: str = "runs/corpus"
    """The corpus folder: one folder per city and corpus.json."""
    networks: int = 30
    """How many cities."""
    seed: int = 0
    """The corpus seed: every parameter and the tools' seeds are drawn from (seed, city index)."""
    duration: float = 3600.0
    """Episode length (s): the .sumocfg's end and the demand's."""
    check: bool = True
    """Build each city's env (its own process) and draw a city again where no signal maps (check=false: skip)."""
    probe: str = "none"
    """A rule-based controller (max_pressure, advanced_max_pressure, fixed_time) run for one clean episode
    (seed 0) of each checked city; its ATT, share of planned vehicles arrived and teleports go into corpus.json."""
    progress: bool = True
    """Print each city as it is made."""


@dataclass
class TrainControllerCommand(ControllerTrainConfig):
    """``mdrc train-controller``: DQN training of a learned controller (the paper's settings)."""

    defaults: list[Any] = group_defaults(("scenario", "jinan_1"), ("controller", "advanced_mplight"))
    scenario: ScenarioConfig = MISSING
    """The city trained on: the scenario group, as ``mdrc simulate`` reads it."""
    controller: Any = MISSING
    env: EnvConfig = field(default_factory=EnvConfig)
    """Env settings, as ``mdrc simulate`` reads them; the features and reward are the controller's, and
    ``env.episode_seconds`` is ``episode_seconds`` (give one)."""
    resume: bool = False
    """Continue the run in out_dir where it stopped."""
    ship: bool = False
    """Copy the result into the package's shipped checkpoints."""

@dataclass
class TrainRecoveryCommand(RecoveryTrainConfig):
    """``mdrc train-recovery``: single-city training of the MDRC denoiser."""

    defaults: list[Any] = group_defaults(("scenario", "jinan_2"))
    scenario: ScenarioConfig = MISSING
    """The city trained on: the scenario group, as ``mdrc simulate`` reads it."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Env settings of the recording (``env.features`` are the features recorded); with ``data``, a setting given
    that the data were not recorded with is refused (no env is built)."""
    data: Any = None
    """A city buffer folder or a (legacy) trajectory file to train on; None: a recording, collected (or reused from the store)."""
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
    """Source cities, as ``mdrc collect --scenarios`` takes them (a bundled name, a city's files, an option of
    $MDRC_CONFIG_PATH, with changes as a spec: ``my_city:unmappable=skip``), or their data (buffer folders,
    trajectory files). A city without a buffer is recorded with its settings."""
    method: str = "reptile"
    """reptile; pooled (plain training on the pooled source windows with Reptile's gradient steps); fomaml (first-order MAML)."""
    held_out: Any = None
    """A city (a spec, as ``sources``) or its data kept out, whose one-step fidelity is logged every meta-epoch."""
    collect_seeds: list[int] = field(default_factory=lambda: [0])
    """Seeds of the recordings of named cities without a buffer (one episode each)."""
    resume: bool = False
    """Continue the run in out_dir/name where it stopped."""
    ship: bool = False
    """Also write the model into the package as mdrc__<name>.pt (defense.model=<name>)."""

@dataclass
class FinetuneCommand(_CityData, FewShotConfig):
    """``mdrc finetune``: adapt a recovery model to a target city on K clean samples."""

    defaults: list[Any] = group_defaults(("scenario", "jinan_1"))
    scenario: ScenarioConfig = MISSING
    """The target city: the scenario group, as ``mdrc simulate`` reads it."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Env settings of the target recording, when one is made; with ``data`` or the city's buffer, a setting given
    that the data were not recorded with is refused (no env is built)."""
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


@dataclass
class ServeCommand:
    """``mdrc serve``: the recovery service (HTTP/JSON): readings in, a validated phase per intersection out."""

    defaults: list[Any] = group_defaults(("scenario", "jinan_1"), ("controller", "advanced_max_pressure"), ("defense", "mdrc"))
    scenario: ScenarioConfig = MISSING
    """The city served: its layout, controller and signal plan come from its files."""
    controller: ControllerConfig = MISSING
    defense: Any = MISSING
    """The defense group (``defense=mdrc``, the deployable default; ``defense.model=<ONNX export>`` runs it in onnxruntime)."""
    env: EnvConfig = field(default_factory=EnvConfig)
    host: str = "127.0.0.1"
    """The address bound (anything but loopback needs a token)."""
    port: int = 8765
    token: str | None = None
    """Required of every cycle request as 'Authorization: Bearer <token>' when given."""
    deadline_ms: float = 200.0
    """Longest a cycle may take before the safe fallback (the current phases) answers it."""
    max_green: float | None = None
    """The plan's longest green (s) when the plan comes from the scenario (None: no limit)."""
    plan: str | None = None
    """A plan file (the JSON of SignalPlan.to_json) instead of the scenario's plan."""
    max_body_kb: int = 1024
    """Largest request body (KiB)."""
    faults: bool = False
    """Accept fault injection (POST /fault: a slow or crashing model), for soak tests; never in a deployment."""


@dataclass
class FieldCommand:
    """``mdrc field``: SUMO as the field device of a recovery service (``mdrc serve``), over the network."""

    defaults: list[Any] = group_defaults(("scenario", "jinan_1"), ("attack", "none"))
    scenario: ScenarioConfig = MISSING
    """The city simulated: the one the service serves."""
    attack: Any = MISSING
    """An attack applied on the field side, between the sensors and the network."""
    env: EnvConfig = field(default_factory=EnvConfig)
    url: str = "http://127.0.0.1:8765"
    seed: int = 0
    token: str | None = None
    road_flows: bool = True
    """Send the road loops (the default defense reads them)."""
    rate_hz: float | None = None
    """Cycles per wall-clock second (None: as fast as the service answers)."""
    timeout_ms: float = 1000.0
    """How long a cycle waits for its answer before the field keeps its phases (counted unavailable)."""
    out: str | None = None
    """Write the summary and the per-cycle log as JSON here."""
    progress: bool = True
    log: str | None = None
    """Replay a vendored real controller log (``udot_6387``, ``udot_7115``) as the field instead of SUMO, open loop
    (the answers validated, not applied; ``mdrc_rl.serving.log_field``), to a service of one intersection
    (``mdrc serve --scenario grid1x1`` with the road-loop checks off: a log has no entry loops)."""
    log_start: float = 0.0
    """Seconds from the log's first event where the replay starts."""
    log_seconds: int = 3600
    """Seconds of the log replayed (a multiple of 15)."""


@dataclass
class ExportCommand:
    """``mdrc export``: the recovery model for edge runtimes (the denoiser as ONNX graphs, the sampler's settings as JSON)."""

    model: str = DEPLOYED_MDRC["model"]
    """The model exported: a shipped name (jinan_2, all_networks, ...) or a checkpoint file; by default the
    deployable defense's own (jinan_2_T150)."""
    format: str = "onnx"
    """The export format (onnx: condition.onnx, step.onnx and recovery.json in one folder)."""
    out: Any = None
    """The export's folder; None: runs/export/<model name>."""


COMMANDS: dict[str, type] = {
    "scenarios": ScenariosCommand,
    "simulate": SimulateCommand,
    "compare": CompareCommand,
    "collect": CollectCommand,
    "corpus": CorpusCommand,
    "train_controller": TrainControllerCommand,
    "train_recovery": TrainRecoveryCommand,
    "meta_train": MetaTrainCommand,
    "finetune": FinetuneCommand,
    "export": ExportCommand,
    "serve": ServeCommand,
    "field": FieldCommand,
}
