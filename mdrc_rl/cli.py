"""The ``mdrc`` command line.

Every command is a :class:`~mdrc_rl.configs.commands.Command`: a name, a config dataclass
and what runs it. The library's commands are listed here (:data:`LIBRARY_COMMANDS`); the
studies' (the paper's reports and the demos) are found by name in :mod:`mdrc_rl.studies`,
one module each holding ``COMMAND``, so nothing of the library imports them.

``key=value`` arguments anywhere on the line are Hydra overrides of the command's config
(``attack=mad attack.scale=4.0 defense=mdrc env.episode_seconds=600``); the ``--flags`` are
made from the config's fields and become the same overrides (``--seed 3`` is ``seed=3``,
``--render-only`` is ``render_only=true``, ``--quiet`` is ``progress=false``), and each
flag's help is its field's docstring. An unknown key, group option or flag is an error.
``--show-config`` prints the composed config and exits. ``mdrc --help`` lists the commands.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import importlib
import inspect
import json
import pkgutil
import re
import statistics
import sys
import textwrap
from collections.abc import Sequence

from mdrc_rl.configs import commands as command_configs
from mdrc_rl.configs.commands import Command, Report

#: An override token: a Hydra key (dotted, maybe with + or ~) followed by '='.
_OVERRIDE = re.compile(r"^(\+{1,2}|~)?[A-Za-z_][\w.]*=")
#: Config fields that select an option of a config group: their flag value is not quoted.
_GROUP_FIELDS = ("scenario", "controller", "attack", "defense")
#: The training commands: settings given that their trainer would not use are refused (:mod:`mdrc_rl.trainers.given`).
TRAINING_COMMANDS = ("train_controller", "train_recovery", "meta_train", "finetune")
#: The package the studies' commands are found in (by module name: ``meta-report`` is ``meta_report``).
STUDIES = "mdrc_rl.studies"


# ------------------------------------------------------------------------ the library's commands
def _scenarios(cfg, command_line: str) -> str:
    from mdrc_rl.scenarios import format_scenario_table, load_scenario

    if cfg.inspect is None:
        return format_scenario_table()
    import warnings

    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.envs.inspect import describe_signals, format_signals

    built = load_scenario(cfg.inspect)  # unknown names and missing files fail before SUMO starts
    with warnings.catch_warnings():  # the signals that cannot be mapped are printed with their reason
        warnings.simplefilter("ignore")
        env = TrafficSignalEnv(built, unmappable="skip")
    try:
        return format_signals(describe_signals(env))
    finally:
        env.close()


def _plain(node) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(node, resolve=True)


def _episode(cfg, controller, seed: int) -> dict:
    from mdrc_rl.runs.grid import episode_config, run_config

    config = episode_config(_plain(cfg.scenario), controller, seed, _plain(cfg.attack), _plain(cfg.defense), _plain(cfg.env))
    return run_config(config, progress=bool(cfg.progress))


def _write_metrics(path, results) -> str:
    from mdrc_rl.io import write_json_atomic

    if not path:
        return ""
    write_json_atomic(path, results)
    return f"\nmetrics written to {path}"


def _oracle_line(defense) -> str:
    """A line saying what the defense was told that a deployment would not know ("" when it ran blind)."""
    from mdrc_rl.transforms.defense_factory import oracle_knowledge

    told = oracle_knowledge(_plain(defense))
    if not told:
        return ""
    return f"\ndefense: oracle setting, told {' and '.join(told)}; defense=mdrc is the blind, deployable defense"


def _simulate(cfg, command_line: str) -> str:
    from mdrc_rl.runs import format_metrics_table

    result = _episode(cfg, _plain(cfg.controller), cfg.seed)
    return format_metrics_table([result]) + _oracle_line(cfg.defense) + _write_metrics(cfg.out, result)


def _mean_row(rows: list[dict]) -> dict:
    out = dict(rows[0])
    out["seed"] = "mean of " + ",".join(str(r["seed"]) for r in rows)
    for key, value in rows[0].items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and key != "seed":
            out[key] = statistics.fmean(float(r[key]) for r in rows)
    return out


def _compare(cfg, command_line: str) -> str:
    from mdrc_rl.configs.checks import controller_specs
    from mdrc_rl.runs import format_metrics_table
    from mdrc_rl.runs.grid import episode_config, run_config

    groups = [_plain(cfg[g]) for g in ("scenario", "attack", "defense", "env")]
    # Every episode resolves (controllers, their checkpoints, attack, defense) before the first one runs.
    plan = [[episode_config(groups[0], c, seed, *groups[1:]) for seed in cfg.seeds] for c in controller_specs(cfg)]
    for episodes in plan:  # and each controller's defense builds (its model, on that controller's features)
        _build_defense(episodes[0])
    results, table = [], []
    for episodes in plan:
        rows = [run_config(e, progress=bool(cfg.progress)) for e in episodes]
        results += rows
        table.append(_mean_row(rows) if len(rows) > 1 else rows[0])
    return format_metrics_table(table) + _oracle_line(cfg.defense) + _write_metrics(cfg.out, results)


def _build_defense(episode: dict) -> None:
    """Build the defense of a resolved episode config once, so what only its build checks fails before any episode."""
    from mdrc_rl.transforms.defense_factory import make_defense

    defense = {k: v for k, v in episode["defense"].items() if k != "checkpoint_sha256"}
    make_defense(defense, episode["env"]["features"], attack=episode["attack"], seed=episode["seed"])


def _train_controller(cfg, command_line: str) -> dict:
    from mdrc_rl.trainers.controller_run import train_controller

    return train_controller(cfg)


def _meta_train(cfg, command_line: str) -> dict:
    from mdrc_rl.trainers.meta_run import meta_train

    return meta_train(cfg)


def _finetune(cfg, command_line: str) -> dict:
    from mdrc_rl.trainers.meta_run import finetune

    return finetune(cfg)


def _serve(cfg, command_line: str) -> str:
    from mdrc_rl.serving.app import check_binding, serve
    from mdrc_rl.serving.pipeline import RecoveryPipeline
    from mdrc_rl.serving.plan import SignalPlan

    check_binding(cfg.host, cfg.token)  # before minutes of loading
    env = _plain(cfg.env)
    plan = None if cfg.plan is None else SignalPlan.from_file(cfg.plan)
    pipeline = RecoveryPipeline(_plain(cfg.scenario), _plain(cfg.controller), _plain(cfg.defense), plan=plan,
                                max_green=cfg.max_green, **env)  # fmt: skip
    serve(pipeline, cfg.host, cfg.port, cfg.token, cfg.deadline_ms, cfg.max_body_kb, cfg.faults)
    return "stopped"


def _field(cfg, command_line: str) -> dict:
    import asyncio

    from mdrc_rl.serving.field import run_field

    if cfg.log is not None:
        from mdrc_rl.data import REAL_FILES
        from mdrc_rl.serving.log_field import log_steps, replay_log

        if cfg.log not in REAL_FILES or cfg.log.endswith("_detectors"):
            raise ValueError(f"log must be one of the vendored logs ['udot_6387', 'udot_7115'], got {cfg.log!r}")
        steps = log_steps(cfg.log, float(cfg.log_start), int(cfg.log_seconds))
        summary = asyncio.run(replay_log(cfg.url.rstrip("/"), steps, token=cfg.token, rate_hz=cfg.rate_hz,
                                         timeout_ms=cfg.timeout_ms, seed=cfg.seed, progress=bool(cfg.progress)))  # fmt: skip
        _write_metrics(cfg.out, summary)
        return {k: v for k, v in summary.items() if k != "log"}
    attack = _plain(cfg.attack)
    summary = asyncio.run(run_field(cfg.url.rstrip("/"), _plain(cfg.scenario), seed=cfg.seed, token=cfg.token,
                                    road_flows=cfg.road_flows, rate_hz=cfg.rate_hz, timeout_ms=cfg.timeout_ms,
                                    attack=None if attack.get("name", "none") == "none" else attack,
                                    progress=bool(cfg.progress), **_plain(cfg.env)))  # fmt: skip
    _write_metrics(cfg.out, summary)
    return {k: v for k, v in summary.items() if k not in ("log", "metrics")}


def _export(cfg, command_line: str) -> dict:
    from pathlib import Path

    from mdrc_rl.serving.onnx_export import FORMAT_NAMES, export_onnx

    if cfg.format not in FORMAT_NAMES:
        raise ValueError(f"format must be one of {list(FORMAT_NAMES)}, got {cfg.format!r}")
    out = cfg.out if cfg.out is not None else Path("runs/export") / Path(str(cfg.model)).stem.split("--")[0]
    meta = export_onnx(cfg.model, out)
    return {k: meta[k] for k in ("folder", "model", "checkpoint_sha256", "opset", "max_abs_difference", "tolerance")}


def _train_recovery(cfg, command_line: str) -> dict:
    from mdrc_rl.trainers.recovery_run import train_recovery

    return train_recovery(cfg)


def _collect(cfg, command_line: str) -> str:
    from mdrc_rl.collectors import collect
    from mdrc_rl.configs.checks import check_writable

    check_writable("root", cfg.root, directory=True)
    env = _plain(cfg.env)
    features = env.pop("features")
    summaries = collect(_collect_cities(cfg), _plain(cfg.controller), list(cfg.seeds), epsilon=cfg.epsilon,
                        attack=_collect_attack(cfg), features=features, env=env, root=cfg.root,
                        workers=cfg.workers, backend=cfg.backend, progress=cfg.progress)  # fmt: skip
    return format_buffer_summaries(summaries)


def _collect_attack(cfg) -> dict | None:
    """The attack ``mdrc collect`` runs (None: clean): its ``attack`` group, or the same attack given as ``attack_spec``."""
    from mdrc_rl.configs import option_from_spec, resolve_option

    attack = option_from_spec("attack", cfg.attack_spec) if cfg.attack_spec != "none" else resolve_option("attack", cfg.attack)
    return None if attack["name"] == "none" else attack


def _collect_cities(cfg) -> list[dict]:
    """The cities ``mdrc collect`` runs: its ``scenario`` group, or each spec of ``scenarios`` (then each city of
    ``corpus``) read as that group reads it.

    Raises:
        ValueError: both given (``scenario.*`` settings would be ignored), or a bad spec.
    """
    from mdrc_rl.runs.config import scenario_from_spec
    from mdrc_rl.scenarios.corpus import corpus_sumocfgs

    specs = [*cfg.scenarios, *(f"{p}:unmappable=skip" for p in (corpus_sumocfgs(cfg.corpus) if cfg.corpus else ()))]
    if not specs:
        return [_plain(cfg.scenario)]
    if _plain(cfg.scenario) != _plain(load_command_config("collect").scenario):
        raise ValueError(f"give one city with --scenario and its scenario.* settings, or several with --scenarios "
                         f"{list(cfg.scenarios)} or --corpus (each with its settings as a spec: my_city:unmappable=skip), "
                         f"not both")  # fmt: skip
    return [scenario_from_spec(spec) for spec in specs]


def _corpus(cfg, command_line: str) -> str:
    import time
    from concurrent.futures.process import BrokenProcessPool

    from mdrc_rl.scenarios.corpus import MANIFEST, format_corpus, generate_corpus

    started = time.perf_counter()

    def progress(entry: dict) -> None:
        if cfg.progress:
            what = f"dropped index {entry['dropped']['index']}" if "dropped" in entry else entry["name"]
            print(f"[{time.perf_counter() - started:6.1f} s] {what}", file=sys.stderr, flush=True)

    if not cfg.check:
        manifest = generate_corpus(cfg.out, cfg.networks, cfg.seed, duration=cfg.duration, progress=progress)
    else:
        from mdrc_rl.collectors.collect import worker_pool
        from mdrc_rl.envs.inspect import city_mapping

        # libsumo holds one simulation per process: the cities' envs open, one after another, in a worker.
        with worker_pool(1) as pool:
            def in_worker(task, path, *args):
                try:
                    return pool.submit(task, str(path), *args).result()
                except BrokenProcessPool as err:
                    raise OSError(f"the env check's process died on {path} (SUMO crashed?)") from err

            probe = None if cfg.probe == "none" else lambda path: in_worker(probe_city, path, cfg.probe)
            manifest = generate_corpus(cfg.out, cfg.networks, cfg.seed, duration=cfg.duration, progress=progress,
                                       check=lambda path: in_worker(city_mapping, path), probe=probe)  # fmt: skip
    seconds = time.perf_counter() - started
    return (format_corpus(manifest) + f"\n{len(manifest['cities'])} cities ({len(manifest['dropped'])} dropped) in "
            f"{seconds:.0f} s; manifest {cfg.out}/{MANIFEST}")  # fmt: skip


def probe_city(path: str, controller: str) -> dict:
    """One clean episode (seed 0) of a city's files under a rule-based controller: what ``mdrc corpus --probe`` keeps.

    Returns:
        ``{"controller", "seed", "att", "arrived" (share of planned vehicles), "teleports", "mean_waiting_vehicles"}``.
    """
    from mdrc_rl.configs import option_from_spec
    from mdrc_rl.runs.grid import episode_config, run_config

    scenario = _plain(load_command_config("collect", [f"scenario={path}", "scenario.unmappable=skip"]).scenario)
    result = run_config(episode_config(scenario, option_from_spec("controller", controller), 0))
    return {"controller": controller, "seed": 0, "att": round(result["att"], 2),
            "arrived": round(result["throughput"] / max(result["vehicles_planned"], 1), 4), "teleports": result["teleports"],
            "mean_waiting_vehicles": round(result["mean_waiting_vehicles"], 2)}  # fmt: skip


def format_buffer_summaries(summaries: dict[str, dict]) -> str:
    """Per city: the episodes present, transitions, and the range of every stored feature.

    Examples:
        >>> rng = {"pressure": {"min": -2.0, "p1": -1.0, "p50": 0.0, "p99": 5.5, "max": 9.0, "mean": 0.4}}
        >>> print(format_buffer_summaries({"grid2x2": {"path": "runs/buffers/grid2x2", "episodes": 2,
        ...                                            "transitions": 64, "state_range": rng}}))
        city     episodes  transitions  feature   min   p1   p50   p99   max  mean  buffer
        grid2x2         2           64  pressure  -2.0  -1.0  0.0  5.5  9.0  0.4  runs/buffers/grid2x2
    """
    head = ["city", "episodes", "transitions", "feature", "min", "p1", "p50", "p99", "max", "mean", "buffer"]
    rows = []
    for city, s in summaries.items():
        for i, (feature, r) in enumerate(s["state_range"].items() or [("-", {})]):
            first = [city, str(s["episodes"]), str(s["transitions"])] if i == 0 else ["", "", ""]
            stats = [f"{r[k]:.1f}" if k in r else "-" for k in ("min", "p1", "p50", "p99", "max", "mean")]
            rows.append([*first, feature, *stats, s["path"] if i == 0 else ""])
    widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
    right = {1, 2, 4, 5, 6, 7, 8, 9}
    return "\n".join("  ".join(c.rjust(w) if j in right else c.ljust(w) for j, (c, w) in enumerate(zip(r, widths, strict=True))).rstrip()
                     for r in [head, *rows])


#: The library's commands (the studies' are found in :mod:`mdrc_rl.studies`).
LIBRARY_COMMANDS: dict[str, Command] = {
    c.name: c
    for c in (
        Command("scenarios", command_configs.ScenariosCommand, _scenarios),
        Command("simulate", command_configs.SimulateCommand, _simulate),
        Command("compare", command_configs.CompareCommand, _compare),
        Command("collect", command_configs.CollectCommand, _collect, flags={"--attack": "attack_spec"}),
        Command("corpus", command_configs.CorpusCommand, _corpus),
        Command("train-controller", command_configs.TrainControllerCommand, _train_controller),
        Command("train-recovery", command_configs.TrainRecoveryCommand, _train_recovery),
        Command("meta-train", command_configs.MetaTrainCommand, _meta_train),
        Command("finetune", command_configs.FinetuneCommand, _finetune),
        Command("export", command_configs.ExportCommand, _export),
        Command("serve", command_configs.ServeCommand, _serve),
        Command("field", command_configs.FieldCommand, _field),
    )
}


# ------------------------------------------------------------------------ finding commands
def study_command(name: str) -> Command | None:
    """The study command ``name`` (``mdrc_rl.studies.<name with _>.COMMAND``), or None."""
    module_name = f"{STUDIES}.{name.replace('-', '_')}"
    if not re.fullmatch(r"[a-z][a-z0-9-]*", name) or importlib.util.find_spec(module_name) is None:
        return None
    found = getattr(importlib.import_module(module_name), "COMMAND", None)
    return found if isinstance(found, Command) and found.name == name else None


def all_commands() -> dict[str, Command]:
    """Every command: the library's and each study module's ``COMMAND``, by name."""
    out = dict(LIBRARY_COMMANDS)
    studies = importlib.import_module(STUDIES)
    for info in pkgutil.iter_modules(studies.__path__):
        found = study_command(info.name.replace("_", "-"))
        if found is not None:
            out[found.name] = found
    return dict(sorted(out.items()))


def command(name: str) -> Command:
    """A command by name.

    Raises:
        ValueError: no such command; the message lists them.
    """
    found = LIBRARY_COMMANDS.get(name) or study_command(name)
    if found is None:
        raise ValueError(f"unknown command {name!r}; expected one of {sorted(all_commands())}")
    return found


def load_command_config(name: str, overrides: Sequence[str] = ()):
    """A command's composed config (``name`` as typed or as its config name: ``meta-report``, ``meta_report``)."""
    from mdrc_rl.runs.config import load_config, register_command

    found = command(name.replace("_", "-"))
    register_command(found.config_name, found.config)
    return load_config(found.config_name, overrides)


# ------------------------------------------------------------------------ flags from the config
@functools.cache
def field_docs(config: type) -> dict[str, str]:
    """The docstring under each field of a config dataclass (and its bases), first sentence.

    Examples:
        >>> field_docs(command_configs.SimulateCommand)["seed"]
        "SUMO seed; the attack's and the defense's draws are seeded with it too."
    """
    docs: dict[str, str] = {}
    for cls in reversed(config.__mro__):
        if cls is object or not dataclasses.is_dataclass(cls):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body
        for node, after in zip(body, body[1:], strict=False):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                    and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):  # fmt: skip
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _kind(annotation: str, default) -> str | None:
    """How a field of this type is given as a flag (see :func:`command_flags`); None: not as a flag."""
    text = annotation.replace(" ", "")
    if text == "bool":
        return "false" if default is True else "true"
    if text in ("int", "int|None"):
        return "int"
    if text == "list[int]":
        return "ints"
    if text == "list[str]":
        return "list"
    if text in ("str", "str|None", "float", "float|None", "Any"):
        return "value"
    return None  # nested configs (env), dicts, the defaults list


def command_flags(found: Command) -> dict[str, tuple[str, str, str]]:
    """Flag -> (config key, kind, help) of a command, made from its config's fields.

    Kinds: ``value``, ``int``, ``list``, ``ints``, and ``true`` / ``false`` for switches (a
    bool field that is false by default is ``--name``; ``progress`` is ``--quiet``).

    Examples:
        >>> flags = command_flags(command("simulate"))
        >>> flags["--seed"][:2], flags["--quiet"][:2], flags["--scenario"][:2]
        (('seed', 'int'), ('progress', 'false'), ('scenario', 'value'))
    """
    docs = field_docs(found.config)
    out = {}
    for f in dataclasses.fields(found.config):
        if f.name == "defaults":
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        kind = "value" if f.name in _GROUP_FIELDS else _kind(annotation, default)
        if kind is None:
            continue
        if f.name == "progress":
            out["--quiet"] = ("progress", "false", "no progress bars (progress=false)")
        elif kind != "false":
            out["--" + f.name.replace("_", "-")] = (f.name, kind, docs.get(f.name, f"sets {f.name}"))
    for flag, key in found.flags.items():
        out[flag] = (key, "value", f"sets {key}")
    return out


def command_help(found: Command) -> str:
    """A command's one-line help: its config's docstring without the ``mdrc name``: prefix."""
    first = (found.config.__doc__ or found.name).strip().split("\n")[0]
    return re.sub(r"^``mdrc [\w-]+``:\s*", "", first).rstrip(".")


def _quote(value: str) -> str:
    """A value as a quoted Hydra string (attack specs hold ':', '=' and ',')."""
    return "'" + str(value).replace("\\", "\\\\").replace("'", "\\'") + "'"


def flag_overrides(found: Command, args: argparse.Namespace) -> list[str]:
    """The Hydra overrides the ``--flags`` given stand for.

    Examples:
        >>> ns = argparse.Namespace(scenarios=["jinan_1"], attacks=["mad:scale=4.0,queries=64"], seeds=None)
        >>> flag_overrides(command("attacks-report"), ns)
        ["scenarios=['jinan_1']", "attacks=['mad:scale=4.0,queries=64']"]
    """
    out = []
    for flag, (key, kind, _) in command_flags(found).items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"), None)
        if value is None or value is False:
            continue
        if kind in ("true", "false"):
            out.append(f"{key}={kind}")
        elif kind == "list":
            out.append(f"{key}=[{','.join(_quote(v) for v in value)}]")
        elif kind == "ints":
            out.append(f"{key}=[{','.join(str(v) for v in value)}]")
        elif kind == "int":
            out.append(f"{key}={value}")
        else:
            out.append(f"{key}={value if key in _GROUP_FIELDS else _quote(value)}")
    return out


def split_overrides(tokens: Sequence[str]) -> tuple[list[str], list[str]]:
    """(flags and their values, ``key=value`` overrides), wherever the overrides stand.

    Examples:
        >>> split_overrides(["seed=2", "--scenario", "grid2x2", "attack=mad", "--quiet"])
        (['--scenario', 'grid2x2', '--quiet'], ['seed=2', 'attack=mad'])
    """
    rest, overrides = [], []
    for token in tokens:
        (overrides if _OVERRIDE.match(token) else rest).append(token)
    return rest, overrides


def build_parser(commands: dict[str, Command] | None = None) -> argparse.ArgumentParser:
    """The argument parser of ``commands`` (all by default; flags only: overrides are taken out before it runs)."""
    parser = argparse.ArgumentParser(prog="mdrc", description=__doc__.split("\n")[0],
                                     epilog="key=value overrides of the command's config may stand anywhere after the command.")  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    for name, found in (commands if commands is not None else all_commands()).items():
        text = command_help(found)
        p = sub.add_parser(name, help=text, description=f"{text}; config `{found.config_name}`")
        p.add_argument("--show-config", action="store_true", help="print the composed config (YAML) and exit")
        for flag, (key, kind, doc) in command_flags(found).items():
            if kind in ("true", "false"):
                p.add_argument(flag, action="store_true", help=f"{doc} ({key}={kind})")
            elif kind in ("list", "ints"):
                p.add_argument(flag, nargs="+", type=int if kind == "ints" else str, help=doc)
            else:
                p.add_argument(flag, type=int if kind == "int" else str, help=doc)
    return parser


def parse(argv: Sequence[str]) -> tuple[Command | None, object]:
    """The command and its composed, checked config (``None`` for ``--show-config``, which is checked the same way)."""
    from mdrc_rl.configs.checks import check_command

    argv = list(argv)
    if argv[:2] == ["scenarios", "inspect"]:  # `mdrc scenarios inspect NAME` reads as --inspect NAME
        argv = ["scenarios", "--inspect", *argv[2:]]
    named = argv[0] if argv and not argv[0].startswith("-") else None
    found = (LIBRARY_COMMANDS.get(named) or study_command(named)) if named else None
    rest, overrides = split_overrides(argv[1:]) if named else (argv[1:], [])
    # Only the command named is imported and built; help and unknown names need them all.
    args = build_parser({named: found} if found else None).parse_args(argv[:1] + rest)
    found = command(args.command)
    from_flags = flag_overrides(found, args)
    keys = {o.split("=", 1)[0].lstrip("+~") for o in overrides}
    both = sorted(k for k in (f.split("=", 1)[0] for f in from_flags) if k in keys)
    if both:
        raise ValueError(f"{both} given both as a flag and as key=value; give each setting once")
    cfg = check_command(found.config_name, load_command_config(found.name, [*from_flags, *overrides]))
    if found.config_name in TRAINING_COMMANDS:  # what only the command line tells: which settings were given
        from mdrc_rl.trainers.given import check_given

        check_given(found.config_name, cfg, [*from_flags, *overrides])
    if args.show_config:  # checked first: what it prints is a config the run takes
        from omegaconf import OmegaConf

        print(OmegaConf.to_yaml(cfg), end="")
        return None, cfg
    return found, cfg


def _command_line(name: str) -> str:
    """The command as typed, for a report's "Made by" line (just the name when called from code)."""
    if sys.argv[1:2] == [name]:
        return " ".join(["mdrc", name, *sys.argv[2:]])
    return f"mdrc {name}"


def run(found: Command, cfg) -> int:
    """Run a command on its config: print what it returns; a report's page is written to ``cfg.report``."""
    if isinstance(found, Report) and "backend" in cfg:
        from mdrc_rl.runs.runner import grid_settings

        with grid_settings(cfg.backend, cfg.workers or None, cfg.memory_mb if cfg.memory_mb >= 0 else None):
            out = found.run(cfg, _command_line(found.name))
    else:
        out = found.run(cfg, _command_line(found.name))
    if isinstance(found, Report):
        from mdrc_rl.io import write_text_atomic

        write_text_atomic(cfg.report, out)
    if isinstance(out, dict):
        out = json.dumps(out, indent=2)
    if out:
        print(out)
    return 0


def _set_torch_threads() -> None:
    """One torch thread unless MDRC_TORCH_THREADS says otherwise.

    The networks are small and SUMO runs beside them: measured on this 2-core machine, a
    jinan_1 recovery step took 4.6 ms with one thread and 24 ms with two under load.
    """
    import os

    import torch

    torch.set_num_threads(int(os.environ.get("MDRC_TORCH_THREADS", "1")))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mdrc`` console script."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        found, cfg = parse(argv)
        if found is None:
            return 0
        _set_torch_threads()
        return run(found, cfg)
    except (ValueError, TypeError) as err:
        print(f"mdrc: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a file system that changed under a run (disk full, permissions)
        print(f"mdrc: error: {err.strerror or err}: {err.filename or ''}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
