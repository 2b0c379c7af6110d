"""The ``mdrc`` command line.

Commands:
    mdrc scenarios                      list the bundled scenarios
    mdrc simulate --scenario S --controller C --seed N [--out FILE] [key=value ...]
    mdrc compare --scenario S --controllers A B ... --seeds 0 1 2 [--out FILE] [key=value ...]
    mdrc baselines [--scenarios ...] [--controllers ...] [--seeds ...]   resumable grid + report
    mdrc train-controller --scenario S --controller C [--resume] [--ship] [key=value ...]
    mdrc controllers-report [--seeds 0 1 2]     evaluate shipped controllers, write the report
    mdrc defense-demo [--retrain]       MDRC on jinan_1 under Gaussian 3.5 (the README's main job)
    mdrc train-recovery --scenario S [--resume] [--ship] [key=value ...]   MDRC denoiser, one city
    mdrc attacks-report [--scenarios ...] [--controllers ...] [--attacks name:key=value ...]

Trailing ``key=value`` arguments are Hydra overrides of ``configs/simulate.yaml``
(for example ``env.episode_seconds=600``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Sequence


def _command_line(name: str) -> str:
    """The command as typed, for a report's "Made by" line (just the name when called from code)."""
    if sys.argv[1:2] == [name]:
        return " ".join(["mdrc", name, *sys.argv[2:]])
    return f"mdrc {name}"


def _scenarios(_args) -> int:
    from mdrc_rl.scenarios import format_scenario_table

    print(format_scenario_table())
    return 0


def _overrides(args, controller: str, seed: int) -> list[str]:
    return [f"scenario={args.scenario}", f"controller={controller}", f"seed={seed}", *args.overrides]


def _check_names(scenario: str, controllers: Sequence[str]) -> None:
    from mdrc_rl.controllers import required_features
    from mdrc_rl.scenarios import get_scenario

    get_scenario(scenario)
    for c in controllers:
        required_features(c)


def _run(args, controller: str, seed: int) -> dict:
    from mdrc_rl.config import env_kwargs, load_config
    from mdrc_rl.evaluation import run_episode

    cfg = load_config("simulate", _overrides(args, controller, seed))
    return run_episode(
        cfg.scenario.name,
        cfg.controller.name,
        seed=int(cfg.seed),
        attack=cfg.attack,
        progress=bool(cfg.progress) and not args.quiet,
        **env_kwargs(cfg),
    )


def _simulate(args) -> int:
    from mdrc_rl.evaluation import format_metrics_table
    from mdrc_rl.io import write_json_atomic

    _check_names(args.scenario, [args.controller])
    result = _run(args, args.controller, args.seed)
    print(format_metrics_table([result]))
    if args.out:
        write_json_atomic(args.out, result)
        print(f"metrics written to {args.out}")
    return 0


def _mean_row(rows: list[dict]) -> dict:
    out = dict(rows[0])
    out["seed"] = "mean of " + ",".join(str(r["seed"]) for r in rows)
    for key, value in rows[0].items():
        if isinstance(value, (int, float)) and key != "seed":
            out[key] = statistics.fmean(float(r[key]) for r in rows)
    return out


def _compare(args) -> int:
    from mdrc_rl.evaluation import format_metrics_table
    from mdrc_rl.io import write_json_atomic

    _check_names(args.scenario, args.controllers)
    results, table = [], []
    for controller in args.controllers:
        rows = [_run(args, controller, seed) for seed in args.seeds]
        results += rows
        table.append(_mean_row(rows) if len(rows) > 1 else rows[0])
    print(format_metrics_table(table))
    if args.out:
        write_json_atomic(args.out, results)
        print(f"metrics written to {args.out}")
    return 0


def _baselines(args) -> int:
    from mdrc_rl.evaluation.baselines_report import render
    from mdrc_rl.evaluation.grid import load_results, run_grid
    from mdrc_rl.io import write_text_atomic

    for scenario in args.scenarios:
        _check_names(scenario, args.controllers)
    for scenario in args.scenarios:
        seeds = args.seeds_large if scenario in args.large else args.seeds
        run_grid([scenario], args.controllers, seeds, args.results_dir, progress=not args.quiet)
    command = _command_line("baselines")
    report = render(load_results(args.results_dir), command, args.scenarios, args.controllers)
    write_text_atomic(args.report, report)
    print(report)
    return 0


def _train_controller(args) -> int:
    from mdrc_rl.trainers.controller_run import train_controller

    overrides = [f"scenario={args.scenario}", f"controller={args.controller}", *args.overrides]
    if args.ship:
        overrides.append("ship=true")
    result = train_controller(overrides, resume=args.resume)
    print(json.dumps(result, indent=2))
    return 0


def _defense_demo(args) -> int:
    from mdrc_rl.evaluation.defense_demo import run_demo

    print(run_demo(args.scenario, args.train_scenario, args.seed, args.scale, args.retrain, args.out_dir, not args.quiet))
    return 0


def _recovery_report(args) -> int:
    from mdrc_rl.evaluation import recovery_report
    from mdrc_rl.io import write_text_atomic

    command = _command_line("recovery-report")
    text = recovery_report.report(
        args.scenarios, args.attacks, args.controllers, args.seeds, args.fidelity_dir, args.results_dir,
        (args.baselines_dir, args.controllers_dir), args.attacks_dir, command, not args.quiet,
        closed_loop=not args.fidelity_only,
    )
    write_text_atomic(args.report, text)
    print(text)
    return 0


def _train_recovery(args) -> int:
    from mdrc_rl.trainers.recovery_run import train_recovery

    overrides = [f"scenario={args.scenario}", *args.overrides]
    if args.ship:
        overrides.append("ship=true")
    print(json.dumps(train_recovery(overrides, resume=args.resume), indent=2))
    return 0


def _controllers_report(args) -> int:
    from mdrc_rl.evaluation.controllers_report import render
    from mdrc_rl.io import write_text_atomic

    command = "mdrc controllers-report" + (" --seeds " + " ".join(map(str, args.seeds)) if args.seeds != [0, 1, 2] else "")
    report = render(args.seeds, args.results_dir, args.baselines_dir, args.figures_dir, command, not args.quiet)
    write_text_atomic(args.report, report)
    print(report)
    return 0


def _attacks_report(args) -> int:
    from mdrc_rl.evaluation import attacks_report
    from mdrc_rl.io import write_text_atomic

    for scenario in args.scenarios:
        _check_names(scenario, args.controllers)
    command = _command_line("attacks-report")
    clean_dirs = (args.baselines_dir, args.controllers_dir)
    if args.render_only:
        attacks = [attacks_report.parse_attack_spec(s) for s in args.attacks]
        text = attacks_report.render(
            args.scenarios, args.controllers, attacks, args.seeds, args.results_dir,
            args.figures_dir, command, clean_dirs,
        )
    else:
        text = attacks_report.report(
            args.scenarios, args.controllers, args.attacks, args.seeds, args.results_dir,
            args.figures_dir, command, clean_dirs, progress=not args.quiet,
        )
    write_text_atomic(args.report, text)
    print(text)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mdrc", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("scenarios", help="list the bundled scenarios")
    p.set_defaults(func=_scenarios)

    p = sub.add_parser("simulate", help="one closed-loop episode, metrics printed")
    p.add_argument("--scenario", default="jinan_1")
    p.add_argument("--controller", default="advanced_max_pressure")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="write the metrics as JSON to this file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("overrides", nargs="*", help="Hydra overrides, key=value")
    p.set_defaults(func=_simulate)

    p = sub.add_parser("compare", help="several controllers and seeds, one table")
    p.add_argument("--scenario", default="jinan_1")
    p.add_argument("--controllers", nargs="+", default=["advanced_max_pressure", "fixed_time"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--out", help="write every run's metrics as a JSON list to this file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("overrides", nargs="*", help="Hydra overrides, key=value")
    p.set_defaults(func=_compare)

    from mdrc_rl.controllers import RULE_BASED

    p = sub.add_parser("baselines", help="rule-based controllers on many scenarios (resumable)")
    p.add_argument("--scenarios", nargs="+", default=[
        "jinan_1", "jinan_2", "jinan_3", "hangzhou_1", "hangzhou_2", "newyork_1", "newyork_2", "cologne8"])
    p.add_argument("--controllers", nargs="+", default=list(RULE_BASED))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--large", nargs="*", default=["newyork_1", "newyork_2"],
                   help="scenarios run with --seeds-large only (196 intersections, minutes each)")
    p.add_argument("--seeds-large", nargs="+", type=int, default=[0])
    p.add_argument("--results-dir", default="docs/results/baselines")
    p.add_argument("--report", default="docs/results/baselines.md")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_baselines)

    p = sub.add_parser("train-controller", help="train Advanced-MPLight or Advanced-CoLight (DQN)")
    p.add_argument("--scenario", default="jinan_1")
    p.add_argument("--controller", default="advanced_mplight")
    p.add_argument("--resume", action="store_true", help="continue a killed run where it stopped")
    p.add_argument("--ship", action="store_true", help="copy the result into the package's checkpoints")
    p.add_argument("overrides", nargs="*", help="Hydra overrides of configs/train_controller.yaml")
    p.set_defaults(func=_train_controller)

    p = sub.add_parser("defense-demo", help="clean / attacked / attacked + MDRC on an unseen city")
    p.add_argument("--scenario", default="jinan_1")
    p.add_argument("--train-scenario", default="jinan_2")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scale", type=float, default=3.5, help="Gaussian noise scale")
    p.add_argument("--retrain", action="store_true", help="train the recovery model instead of loading the shipped one")
    p.add_argument("--out-dir", default="docs/results/demo")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_defense_demo)

    from mdrc_rl.evaluation import recovery_report

    p = sub.add_parser("recovery-report", help="recovery fidelity and closed-loop ATT with MDRC (resumable)")
    p.add_argument("--scenarios", nargs="+", default=["jinan_1", "hangzhou_1"])
    p.add_argument("--attacks", nargs="+", default=list(recovery_report.ATTACKS))
    p.add_argument("--controllers", nargs="+", default=list(recovery_report.CONTROLLERS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--fidelity-only", action="store_true", help="skip the closed-loop episodes")
    p.add_argument("--fidelity-dir", default="docs/results/recovery/fidelity")
    p.add_argument("--results-dir", default="docs/results/recovery/closed_loop")
    p.add_argument("--attacks-dir", default="docs/results/attacks")
    p.add_argument("--baselines-dir", default="docs/results/baselines")
    p.add_argument("--controllers-dir", default="docs/results/controllers")
    p.add_argument("--report", default="docs/results/recovery.md")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_recovery_report)

    p = sub.add_parser("train-recovery", help="train the MDRC denoiser on one city's offline data")
    p.add_argument("--scenario", default="jinan_2")
    p.add_argument("--resume", action="store_true", help="continue a killed run where it stopped")
    p.add_argument("--ship", action="store_true", help="copy the result into the package's checkpoints")
    p.add_argument("overrides", nargs="*", help="Hydra overrides of configs/train_recovery.yaml")
    p.set_defaults(func=_train_recovery)

    p = sub.add_parser("controllers-report", help="evaluate the shipped controllers and write the report")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--results-dir", default="docs/results/controllers")
    p.add_argument("--baselines-dir", default="docs/results/baselines")
    p.add_argument("--figures-dir", default="docs/results/figures")
    p.add_argument("--report", default="docs/results/controllers.md")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_controllers_report)

    from mdrc_rl.evaluation import attacks_report

    p = sub.add_parser("attacks-report", help="controllers under every attack, no defense (resumable)")
    p.add_argument("--scenarios", nargs="+", default=["jinan_1", "hangzhou_1"])
    p.add_argument("--controllers", nargs="+", default=list(attacks_report.DEFAULT_CONTROLLERS))
    p.add_argument("--attacks", nargs="+", default=list(attacks_report.DEFAULT_ATTACKS),
                   help="configs/attack/<name>.yaml, with changes as name:key=value,key=value")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--results-dir", default="docs/results/attacks")
    p.add_argument("--baselines-dir", default=attacks_report.RULE_BASED_DIR, help="clean runs of rule-based controllers")
    p.add_argument("--controllers-dir", default=attacks_report.LEARNED_DIR, help="clean runs of learned controllers")
    p.add_argument("--figures-dir", default="docs/results/figures")
    p.add_argument("--report", default="docs/results/attacks.md")
    p.add_argument("--render-only", action="store_true", help="write the report from the results so far")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_attacks_report)
    return parser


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
    args = build_parser().parse_args(argv)
    _set_torch_threads()
    try:
        return args.func(args)
    except (ValueError, TypeError) as err:
        print(f"mdrc: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
