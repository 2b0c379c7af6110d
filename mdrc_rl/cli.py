"""The ``mdrc`` command line.

Every command has a config (``mdrc_rl/configs``: dataclasses registered with Hydra, report
grids as experiments). ``key=value`` arguments anywhere on the line are Hydra overrides of
it (``attack=mad attack.scale=4.0 defense=mdrc env.episode_seconds=600``); the ``--flags``
are shorthands that become the same overrides (``--seed 3`` is ``seed=3``). An unknown key,
group option or flag is an error. ``--show-config`` prints the composed config and exits.

Commands:
    mdrc scenarios                      list the bundled scenarios
    mdrc scenarios inspect S            each signal's movement channels, lanes and phases (S: a name or a .sumocfg)
    mdrc simulate [--scenario S] [--controller C] [--seed N] [--out FILE] [key=value ...]
    mdrc compare [--scenario S] [--controllers A B ...] [--seeds 0 1 2] [key=value ...]
    mdrc baselines [--scenarios ...] [--controllers ...] [--seeds ...]     resumable grid + report
    mdrc train-controller [--scenario S] [--controller C] [--resume] [--ship] [key=value ...]
    mdrc controllers-report [--seeds 0 1 2]     evaluate shipped controllers, write the report
    mdrc defense-demo [--retrain]       MDRC on jinan_1 under Gaussian 3.5 (the README's main job)
    mdrc train-recovery [--scenario S] [--resume] [--ship] [key=value ...]  MDRC denoiser, one city
    mdrc attacks-report [--scenarios ...] [--controllers ...] [--attacks name:key=value ...]
    mdrc recovery-report [--scenarios ...] [--attacks ...] [--fidelity-only]
    mdrc any-city-report [--cities a.sumocfg ...] [--seeds ...] [--render-only]  cities by file
    mdrc collect [--scenarios jinan_1 city.sumocfg ...] [--controller C] [--epsilon 0.1] [--seeds 0 1 2]
                 [--attack gaussian:scale=3.5] [--workers 2] [--backend process|ray] [--root runs/buffers]
    mdrc meta-train --sources jinan_1 hangzhou_1 cologne8 [--held-out C] [--resume] [--ship]   Reptile
    mdrc meta-report [--only hangzhou ...] [--render-only]             leave one network out
    mdrc meta-data-report [--render-only]                              light vs wide data, shared vs per-city scaling
    mdrc blind-report [--render-only]                                  MDRC without oracle noise level or detector
    mdrc defenses-report [--cities ...] [--fidelity-only] [--render-only]  MDRC vs RobustLight, DMBP, ablations
    mdrc finetune --model M --scenario S [--samples 100] [--data-seed 100] [--out FILE]   few-shot
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from collections.abc import Sequence

#: An override token: a Hydra key (dotted, maybe with + or ~) followed by '='.
_OVERRIDE = re.compile(r"^(\+{1,2}|~)?[A-Za-z_][\w.]*=")

# Flag -> (config key, kind); kind: "value", "list", "int", "ints", or "true" / "false" for switches.
_COMMON = {"--quiet": ("progress", "false")}
FLAGS: dict[str, dict[str, tuple[str, str]]] = {
    "scenarios": {"--inspect": ("inspect", "value")},
    "simulate": {"--scenario": ("scenario", "value"), "--controller": ("controller", "value"),
                 "--seed": ("seed", "int"), "--out": ("out", "value"), **_COMMON},
    "compare": {"--scenario": ("scenario", "value"), "--controllers": ("controllers", "list"),
                "--seeds": ("seeds", "ints"), "--out": ("out", "value"), **_COMMON},
    "baselines": {"--scenarios": ("scenarios", "list"), "--controllers": ("controllers", "list"),
                  "--seeds": ("seeds", "ints"), "--large": ("large", "list"), "--seeds-large": ("seeds_large", "ints"),
                  "--store": ("store", "value"), "--report": ("report", "value"), **_COMMON},
    "train-controller": {"--scenario": ("scenario", "value"), "--controller": ("controller", "value"),
                         "--resume": ("resume", "true"), "--ship": ("ship", "true"), **_COMMON},
    "controllers-report": {"--seeds": ("seeds", "ints"), "--store": ("store", "value"),
                           "--figures-dir": ("figures_dir", "value"), "--report": ("report", "value"), **_COMMON},
    "defense-demo": {"--scenario": ("scenario", "value"), "--seed": ("seed", "int"), "--scale": ("attack.scale", "value"),
                     "--train-scenario": ("defense.model", "value"), "--retrain": ("retrain", "true"),
                     "--out-dir": ("out_dir", "value"), **_COMMON},
    "train-recovery": {"--scenario": ("scenario", "value"), "--method": ("method", "value"), "--resume": ("resume", "true"),
                       "--ship": ("ship", "true"), **_COMMON},  # fmt: skip
    "attacks-report": {"--scenarios": ("scenarios", "list"), "--controllers": ("controllers", "list"),
                       "--attacks": ("attacks", "list"), "--seeds": ("seeds", "ints"), "--store": ("store", "value"),
                       "--figures-dir": ("figures_dir", "value"), "--report": ("report", "value"),
                       "--render-only": ("render_only", "true"), **_COMMON},
    "recovery-report": {"--scenarios": ("scenarios", "list"), "--attacks": ("attacks", "list"),
                        "--controllers": ("controllers", "list"), "--seeds": ("seeds", "ints"),
                        "--fidelity-only": ("fidelity_only", "true"), "--store": ("store", "value"),
                        "--report": ("report", "value"), **_COMMON},
    "meta-train": {"--sources": ("sources", "list"), "--held-out": ("held_out", "value"), "--name": ("name", "value"),
                   "--resume": ("resume", "true"), "--ship": ("ship", "true"), **_COMMON},
    "finetune": {"--model": ("model", "value"), "--scenario": ("scenario", "value"), "--samples": ("samples", "int"),
                 "--data-seed": ("data_seed", "int"), "--out": ("out", "value"), **_COMMON},
    "demo": {"--target": ("target", "value"), "--sources": ("sources", "list"), "--out-dir": ("out_dir", "value"), **_COMMON},
    "meta-report": {"--only": ("only", "list"), "--seeds": ("seeds", "ints"), "--store": ("store", "value"),
                    "--report": ("report", "value"), "--render-only": ("render_only", "true"), **_COMMON},
    "blind-report": {"--seeds": ("seeds", "ints"), "--store": ("store", "value"), "--report": ("report", "value"),
                     "--render-only": ("render_only", "true"), **_COMMON},
    "defenses-report": {"--cities": ("cities", "list"), "--seeds": ("seeds", "ints"), "--store": ("store", "value"),
                        "--report": ("report", "value"), "--fidelity-only": ("fidelity_only", "true"),
                        "--render-only": ("render_only", "true"), **_COMMON},
    "meta-data-report": {"--seeds": ("seeds", "ints"), "--store": ("store", "value"), "--report": ("report", "value"),
                         "--render-only": ("render_only", "true"), **_COMMON},
    "any-city-report": {"--cities": ("cities", "list"), "--seeds": ("seeds", "ints"), "--store": ("store", "value"),
                        "--figures-dir": ("figures_dir", "value"), "--report": ("report", "value"),
                        "--render-only": ("render_only", "true"), **_COMMON},
    "collect": {"--scenarios": ("scenarios", "list"), "--controller": ("controller", "value"), "--epsilon": ("epsilon", "value"),
                "--seeds": ("seeds", "ints"), "--attack": ("attack_spec", "value"), "--workers": ("workers", "int"),
                "--backend": ("backend", "value"), "--root": ("root", "value"), **_COMMON},
}  # fmt: skip
HELP = {
    "scenarios": "list the bundled scenarios",
    "simulate": "one closed-loop episode, metrics printed",
    "compare": "several controllers and seeds, one table",
    "baselines": "rule-based controllers on many scenarios (resumable)",
    "train-controller": "train Advanced-MPLight or Advanced-CoLight (DQN)",
    "controllers-report": "evaluate the shipped controllers and write the report",
    "defense-demo": "clean / attacked / attacked + MDRC on demand the model never saw",
    "train-recovery": "train the MDRC denoiser (or a per-city baseline's, --method) on one city's offline data",
    "attacks-report": "controllers under every attack, no defense (resumable)",
    "recovery-report": "recovery fidelity and closed-loop ATT with MDRC (resumable)",
    "any-city-report": "controllers, attacks and MDRC on cities given by their SUMO files (resumable)",
    "meta-train": "Reptile meta-training of the MDRC denoiser across source cities (resumable)",
    "demo": "the whole pipeline: collect, meta-train, few-shot, defend an unseen network",
    "meta-report": "leave one network out: Reptile vs pooled vs single-source vs target, zero- and few-shot",
    "blind-report": "MDRC with an estimated noise level and imperfect fault detectors, beside the oracle",
    "defenses-report": "MDRC against RobustLight, DMBP, the paper's ablations and classical estimators",
    "meta-data-report": "what a meta-model learns from (light or wide data) and how it scales (shared or per city)",
    "finetune": "adapt a recovery model to a target city on K clean samples",
    "collect": "clean transitions of several cities into one on-disk replay buffer each (resumable)",
}


def _quote(value: str) -> str:
    """A value as a quoted Hydra string (attack specs hold ':', '=' and ',')."""
    return "'" + str(value).replace("\\", "\\\\").replace("'", "\\'") + "'"


def flag_overrides(command: str, args: argparse.Namespace) -> list[str]:
    """The Hydra overrides the ``--flags`` given stand for.

    Examples:
        >>> ns = argparse.Namespace(scenarios=["jinan_1"], attacks=["mad:scale=4.0,queries=64"], seeds=None)
        >>> flag_overrides("attacks-report", ns)
        ["scenarios=['jinan_1']", "attacks=['mad:scale=4.0,queries=64']"]
    """
    out = []
    for flag, (key, kind) in FLAGS[command].items():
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
            out.append(f"{key}={_quote(value) if key not in ('scenario', 'controller') else value}")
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


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (flags only: overrides are taken out before it runs)."""
    parser = argparse.ArgumentParser(prog="mdrc", description=__doc__.split("\n")[0],
                                     epilog="key=value overrides of the command's config may stand anywhere after the command.")  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    for command, flags in FLAGS.items():
        p = sub.add_parser(command, help=HELP[command], description=f"{HELP[command]}; config `{command.replace('-', '_')}`")
        p.add_argument("--show-config", action="store_true", help="print the composed config (YAML) and exit")
        for flag, (key, kind) in flags.items():
            if kind in ("true", "false"):
                p.add_argument(flag, action="store_true", help=f"{key}={kind}")
            elif kind in ("list", "ints"):
                p.add_argument(flag, nargs="+", type=int if kind == "ints" else str, help=f"sets {key}")
            else:
                p.add_argument(flag, type=int if kind == "int" else str, help=f"sets {key}")
    return parser


def parse(argv: Sequence[str]) -> tuple[str, object]:
    """The command name and its composed, checked config."""
    from mdrc_rl.configs import load_config
    from mdrc_rl.configs.checks import check_command

    argv = list(argv)
    if argv[:2] == ["scenarios", "inspect"]:  # `mdrc scenarios inspect NAME` reads as --inspect NAME
        argv = ["scenarios", "--inspect", *argv[2:]]
    rest, overrides = split_overrides(argv[1:]) if argv and not argv[0].startswith("-") else (argv[1:], [])
    args = build_parser().parse_args(argv[:1] + rest)
    command = args.command
    from_flags = flag_overrides(command, args)
    keys = {o.split("=", 1)[0].lstrip("+~") for o in overrides}
    both = sorted(k for k in (f.split("=", 1)[0] for f in from_flags) if k in keys)
    if both:
        raise ValueError(f"{both} given both as a flag and as key=value; give each setting once")
    cfg = load_config(command.replace("-", "_"), [*from_flags, *overrides])
    if args.show_config:
        from omegaconf import OmegaConf

        print(OmegaConf.to_yaml(cfg), end="")
        return "show-config", cfg
    return command, check_command(command.replace("-", "_"), cfg)


def _command_line(name: str) -> str:
    """The command as typed, for a report's "Made by" line (just the name when called from code)."""
    if sys.argv[1:2] == [name]:
        return " ".join(["mdrc", name, *sys.argv[2:]])
    return f"mdrc {name}"


def _store(cfg):
    from mdrc_rl.evaluation.store import ResultStore

    return ResultStore(cfg.store)


def _plain(node) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(node, resolve=True)


# ------------------------------------------------------------------------------ commands
def _scenarios(cfg) -> int:
    from mdrc_rl.scenarios import format_scenario_table, load_scenario

    if cfg.inspect is None:
        print(format_scenario_table())
        return 0
    import warnings

    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.envs.inspect import describe_signals, format_signals

    built = load_scenario(cfg.inspect)  # unknown names and missing files fail before SUMO starts
    with warnings.catch_warnings():  # the signals that cannot be mapped are printed with their reason
        warnings.simplefilter("ignore")
        env = TrafficSignalEnv(built, unmappable="skip")
    try:
        print(format_signals(describe_signals(env)))
    finally:
        env.close()
    return 0


def _episode(cfg, controller, seed: int) -> dict:
    from mdrc_rl.evaluation.grid import episode_config, run_config

    config = episode_config(_plain(cfg.scenario), controller, seed, _plain(cfg.attack), _plain(cfg.defense), _plain(cfg.env))
    return run_config(config, progress=bool(cfg.progress))


def _simulate(cfg) -> int:
    from mdrc_rl.evaluation import format_metrics_table
    from mdrc_rl.io import write_json_atomic

    result = _episode(cfg, _plain(cfg.controller), cfg.seed)
    print(format_metrics_table([result]))
    if cfg.out:
        write_json_atomic(cfg.out, result)
        print(f"metrics written to {cfg.out}")
    return 0


def _mean_row(rows: list[dict]) -> dict:
    out = dict(rows[0])
    out["seed"] = "mean of " + ",".join(str(r["seed"]) for r in rows)
    for key, value in rows[0].items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and key != "seed":
            out[key] = statistics.fmean(float(r[key]) for r in rows)
    return out


def _compare(cfg) -> int:
    from mdrc_rl.controllers import required_features
    from mdrc_rl.evaluation import format_metrics_table
    from mdrc_rl.io import write_json_atomic

    for c in cfg.controllers:
        required_features(c)
    results, table = [], []
    for controller in cfg.controllers:
        rows = [_episode(cfg, controller, seed) for seed in cfg.seeds]
        results += rows
        table.append(_mean_row(rows) if len(rows) > 1 else rows[0])
    print(format_metrics_table(table))
    if cfg.out:
        write_json_atomic(cfg.out, results)
        print(f"metrics written to {cfg.out}")
    return 0


def _baselines(cfg) -> int:
    from mdrc_rl.evaluation.baselines_report import render
    from mdrc_rl.evaluation.grid import run_grid
    from mdrc_rl.io import write_text_atomic

    store, results = _store(cfg), []
    for scenario in cfg.scenarios:
        seeds = cfg.seeds_large if scenario in cfg.large else cfg.seeds
        results += run_grid(store, [scenario], list(cfg.controllers), list(seeds), env=_plain(cfg.env), progress=cfg.progress)
    report = render(results, _command_line("baselines"), cfg.scenarios, cfg.controllers)
    write_text_atomic(cfg.report, report)
    print(report)
    return 0


def _train_controller(cfg) -> int:
    from mdrc_rl.trainers.controller_run import train_controller

    print(json.dumps(train_controller(cfg), indent=2))
    return 0


def _defense_demo(cfg) -> int:
    from mdrc_rl.evaluation.defense_demo import run_demo

    print(run_demo(cfg, _command_line("defense-demo")))
    return 0


def _write_report(cfg, module: str, command: str) -> int:
    """Run ``mdrc_rl.evaluation.<module>.report(store, cfg, command line)``; write and print its Markdown."""
    import importlib

    from mdrc_rl.io import write_text_atomic

    text = importlib.import_module(f"mdrc_rl.evaluation.{module}").report(_store(cfg), cfg, _command_line(command))
    write_text_atomic(cfg.report, text)
    print(text)
    return 0


def _recovery_report(cfg) -> int:
    return _write_report(cfg, "recovery_report", "recovery-report")


def _demo(cfg) -> int:
    from mdrc_rl.evaluation.meta_demo import run_meta_demo

    print(run_meta_demo(cfg, _command_line("demo")))
    return 0


def _defenses_report(cfg) -> int:
    return _write_report(cfg, "defenses_report", "defenses-report")


def _meta_report(cfg) -> int:
    return _write_report(cfg, "meta_report", "meta-report")


def _blind_report(cfg) -> int:
    return _write_report(cfg, "blind_report", "blind-report")


def _meta_data_report(cfg) -> int:
    return _write_report(cfg, "meta_data_report", "meta-data-report")


def _meta_train(cfg) -> int:
    from mdrc_rl.trainers.meta_run import meta_train

    print(json.dumps(meta_train(cfg), indent=2))
    return 0


def _finetune(cfg) -> int:
    from mdrc_rl.trainers.meta_run import finetune

    print(json.dumps(finetune(cfg), indent=2))
    return 0


def _train_recovery(cfg) -> int:
    from mdrc_rl.trainers.recovery_run import train_recovery

    print(json.dumps(train_recovery(cfg), indent=2))
    return 0


def _controllers_report(cfg) -> int:
    from mdrc_rl.evaluation.controllers_report import render
    from mdrc_rl.io import write_text_atomic

    report = render(_store(cfg), list(cfg.seeds), list(cfg.reference), cfg.figures_dir, _command_line("controllers-report"),
                    env=_plain(cfg.env), progress=cfg.progress)  # fmt: skip
    write_text_atomic(cfg.report, report)
    print(report)
    return 0


def _any_city_report(cfg) -> int:
    return _write_report(cfg, "any_city_report", "any-city-report")


def _attacks_report(cfg) -> int:
    from mdrc_rl.controllers import required_features
    from mdrc_rl.evaluation import attacks_report
    from mdrc_rl.io import write_text_atomic

    for c in cfg.controllers:
        required_features(c)
    text = attacks_report.report(_store(cfg), list(cfg.scenarios), list(cfg.controllers), list(cfg.attacks), list(cfg.seeds),
                                 cfg.figures_dir, _command_line("attacks-report"), env=_plain(cfg.env),
                                 progress=cfg.progress, compute=not cfg.render_only)  # fmt: skip
    write_text_atomic(cfg.report, text)
    print(text)
    return 0


def _collect(cfg) -> int:
    from mdrc_rl.collectors import collect
    from mdrc_rl.configs.checks import check_writable

    check_writable("root", cfg.root, directory=True)
    env = _plain(cfg.env)
    features = env.pop("features")
    summaries = collect(list(cfg.scenarios), _plain(cfg.controller), list(cfg.seeds), epsilon=cfg.epsilon,
                        attack=None if cfg.attack_spec == "none" else cfg.attack_spec, features=features, env=env, root=cfg.root,
                        workers=cfg.workers, backend=cfg.backend, progress=cfg.progress)  # fmt: skip
    print(format_buffer_summaries(summaries))
    return 0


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


COMMANDS = {
    "scenarios": _scenarios, "any-city-report": _any_city_report, "meta-train": _meta_train, "meta-report": _meta_report, "defenses-report": _defenses_report, "meta-data-report": _meta_data_report, "blind-report": _blind_report, "demo": _demo, "finetune": _finetune, "simulate": _simulate, "compare": _compare, "baselines": _baselines,
    "train-controller": _train_controller, "controllers-report": _controllers_report, "defense-demo": _defense_demo,
    "train-recovery": _train_recovery, "attacks-report": _attacks_report, "recovery-report": _recovery_report,
    "collect": _collect,
}  # fmt: skip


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
        command, cfg = parse(argv)
        if command == "show-config":
            return 0
        _set_torch_threads()
        return COMMANDS[command](cfg)
    except (ValueError, TypeError) as err:
        print(f"mdrc: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a file system that changed under a run (disk full, permissions)
        print(f"mdrc: error: {err.strerror or err}: {err.filename or ''}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
