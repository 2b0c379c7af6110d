"""Closed-loop ATT of cross-city recovery models on held-out networks: clean, undefended, each model.

Every episode is a record of the result store (``runs/grid.run_grid``), so a rerun runs only
what is missing and another process may run other cities into the same store. The defense is
``mdrc`` with the model named and the **oracle** noise level (the attack's scale, as in
``meta.md``); ``--blind`` adds the blind spelling (``noise_std=estimate``).

Usage:
    python scripts/cross_city_closed_loop.py --cities cologne8 \
        --models pooled=docs/results/models/cross_city/mdrc__cc_pooled.pt jinan_2=jinan_2 \
        --attacks gaussian:scale=3.5 --seeds 0 1
    python scripts/cross_city_closed_loop.py ... --render-only --out docs/results/cross_city_closed_loop.md

A model trained with ``scaling=per_city`` is named in ``--rescaled``: in each city it then runs
rescaled from that city's ``--rescale-samples`` clean decisions of ``--data-seed`` (the few-shot
samples, never an evaluation seed; its weights unchanged), an artefact of the model store.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

from mdrc_rl.configs import option_from_spec
from mdrc_rl.io import write_text_atomic
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.intervals import mean_interval
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.scenarios.load import scenario_label

CONTROLLER = "advanced_max_pressure"
#: The target-trained model's epochs and the few-shot steps: those of ``mdrc meta-report``.
TARGET_EPOCHS, FEWSHOT_STEPS = 90, 300


def controller_for(name: str, city: str, transfer_from: str | None):
    """``name`` on ``city``: a learned controller's own shipped checkpoint, else ``transfer_from``'s, zero-shot."""
    from mdrc_rl.controllers.learned import controller_checkpoint

    if transfer_from is None:
        return name
    own = controller_checkpoint(name, scenario_label(city))
    return name if own is not None and Path(own).is_file() else {"name": name, "transfer_from": transfer_from}


def city_spec(city: str) -> str:
    """A held-out city as the grid takes it: a bundled name, a file, or a sumo-rl RESCO file by its path in the package."""
    from mdrc_rl.runs.config import sumo_rl_file

    return sumo_rl_file(city) if city.startswith("nets/RESCO/") else city


def att_cell(results: list[dict], clean: float | None) -> str:
    """'mean [95% t interval] (ratio×)' over seeds."""
    atts = [float(r["att"]) for r in results]
    if not atts:
        return "–"
    ratio = f" ({statistics.fmean(atts) / clean:.2f}×)" if clean else ""
    return f"{mean_interval(atts)}{ratio}"


def city_models(args, city: str, models: dict, model_store: ResultStore, run: bool) -> dict[str, str]:
    """Label -> model of one city: the given models, its target-trained model and the few-shot ones (``--ks``).

    A model the model store lacks is trained there unless ``run`` is False; it is then left out.
    """
    from mdrc_rl.diffusion.checkpoint import recovery_path
    from mdrc_rl.studies.meta_models import few_shot_model, target_model

    out = {name: model for name, model in models.items() if name not in args.rescaled}  # never the un-rescaled one
    try:
        for name in args.rescaled:
            out[name] = rescaled_spec(args, city, models[name], model_store, run)
        if args.target:
            out["target"] = str(target_model(model_store, city, args.data_seed, {"epochs": TARGET_EPOCHS}, run, run))
        if args.ks:
            base, _, options = models[args.fewshot_from].partition(",")  # the adapted model runs with the base's options
            base = str(base if base.endswith(".pt") else recovery_path(base))
            for k in args.ks:
                shot = {"samples": int(k), "steps": FEWSHOT_STEPS, "eval_seeds": list(args.seeds)}
                adapted = str(few_shot_model(model_store, base, city, args.data_seed, shot, run, run))
                out[f"{args.fewshot_from} few-shot {k}"] = f"{adapted},{options}" if options else adapted
    except ValueError as err:  # render-only and a model not trained yet
        if run:
            raise
        print(f"{scenario_label(city)}: {err}", file=sys.stderr)
    return out


def rescaled_spec(args, city: str, spec: str, model_store: ResultStore, run: bool) -> str:
    """``spec`` (``path[,defense options]``) with its model rescaled from ``city``'s clean few-shot samples."""
    from types import SimpleNamespace

    from mdrc_rl.studies.meta_data_report import rescaled_model

    path, _, options = spec.partition(",")
    cfg = SimpleNamespace(data_seed=args.data_seed, samples=args.rescale_samples, seeds=list(args.seeds), progress=run)
    new = str(rescaled_model(model_store, Path(path), city, cfg, train=run))
    return f"{new},{options}" if options else new


def ratio(results: list[dict], clean: float | None) -> float | None:
    """Mean ATT over seeds / the clean ATT."""
    return statistics.fmean(float(r["att"]) for r in results) / clean if results and clean else None


def gain_cell(results: list[dict]) -> str:
    """Mean over seeds of each feature's gain / spread of what the controller read (records that carry them)."""
    found = [r for r in results if r.get("observed_gain")]
    if not found:
        return "–"
    cells = []
    for f in range(len(found[0]["observed_gain"])):
        gains = [r["observed_gain"][f] for r in found if r["observed_gain"][f] is not None]
        spreads = [r["observed_spread"][f] for r in found if r["observed_spread"][f] is not None]
        cells.append(f"{statistics.fmean(gains):.2f} / {statistics.fmean(spreads):.2f}" if gains else "–")
    return ", ".join(cells)


def plot_shots(path: Path, curves: dict, shots: list[int], base: str) -> None:
    """ATT / clean against K per network (K = 0: the base zero-shot), with the target-trained model and no defense."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cities = list(curves)
    fig, axes = plt.subplots(1, len(cities), figsize=(3.2 * len(cities), 3.0), squeeze=False)
    for ax, city in zip(axes[0], cities, strict=True):
        c = curves[city]
        ks = [k for k in [0, *shots] if c["shots"].get(k) is not None]
        ax.plot(ks, [c["shots"][k] for k in ks], "o-", label=f"{base} + few-shot K")
        for key, style, label in (("target", "--", "target-trained"), ("undefended", ":", "no defense")):
            if c.get(key) is not None:
                ax.axhline(c[key], linestyle=style, color="grey" if key == "undefended" else "C1", label=label)
        ax.set_title(city, fontsize=9)
        ax.set_xlabel("K (decisions of the target)")
        ax.set_ylabel("ATT / clean (mean over attacks)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cities", nargs="+", required=True)
    parser.add_argument("--models", nargs="+", required=True, help="label=model (a shipped name or a .pt path)")
    parser.add_argument("--attacks", nargs="+", default=["gaussian:scale=3.5"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--controller", default=CONTROLLER)
    parser.add_argument("--transfer-from", default=None,
                        help="a learned controller's city, run zero-shot on the cities without their own checkpoint")
    parser.add_argument("--blind", action="store_true")
    parser.add_argument("--target", action="store_true", help="add each city's model trained on its own episode")
    parser.add_argument("--fewshot-from", default=None, help="the label of --models that --ks adapts")
    parser.add_argument("--ks", nargs="*", type=int, default=[], help="few-shot sample counts K")
    parser.add_argument("--data-seed", type=int, default=100, help="the target episode of --target, --ks and --rescaled")
    parser.add_argument("--rescaled", nargs="*", default=[],
                        help="labels of --models (scaling=per_city) to rescale in each city from its clean samples")
    parser.add_argument("--rescale-samples", type=int, default=100, help="K clean decisions of --rescaled")
    parser.add_argument("--model-store", type=Path, default=Path("docs/results/models"))
    parser.add_argument("--plot", type=Path, default=None, help="ATT / clean against K (with --ks)")
    parser.add_argument("--store", type=Path, default=Path("docs/results/store"))
    parser.add_argument("--render-only", action="store_true", help="run nothing; table what the store holds")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.ks and args.fewshot_from is None:
        parser.error("--ks needs --fewshot-from LABEL (one of --models)")
    if args.data_seed in args.seeds:
        parser.error(f"--data-seed {args.data_seed} is an evaluation seed; the target's samples must come from another")
    torch.set_num_threads(1)
    store, model_store = ResultStore(args.store), ResultStore(args.model_store)
    models = dict(m.split("=", 1) for m in args.models)
    if args.fewshot_from is not None and args.fewshot_from not in models:
        parser.error(f"--fewshot-from {args.fewshot_from!r} is not a label of --models {sorted(models)}")
    unknown = sorted(set(args.rescaled) - set(models))
    if unknown:
        parser.error(f"--rescaled {unknown} are not labels of --models {sorted(models)}")
    not_files = [name for name in args.rescaled if not models[name].partition(",")[0].endswith(".pt")]
    if not_files:
        parser.error(f"--rescaled {not_files} must name model files (.pt), not shipped names")
    if args.rescale_samples < 1:
        parser.error(f"--rescale-samples must be a positive count, got {args.rescale_samples}")
    attacks = {spec: option_from_spec("attack", spec) for spec in args.attacks}
    run = not args.render_only
    rows, summary, curves, gains, features = [], [], {}, [], None
    for city in map(city_spec, args.cities):
        label = scenario_label(city)
        controller = controller_for(args.controller, city, args.transfer_from)
        defenses = {}
        for name, model in city_models(args, city, models, model_store, run).items():
            defenses[f"{name} oracle"] = option_from_spec("defense", f"mdrc_paper:model={model}")
            if args.blind:
                defenses[f"{name} blind"] = option_from_spec("defense", f"mdrc_paper:model={model},noise_std=estimate")
        clean = run_grid(store, [city], [controller], args.seeds, attacks=[None], run=run, progress=run)
        features = features or next((r["config"]["env"]["features"] for r in clean), None)  # the per-feature lists' order
        clean_att = statistics.fmean(float(r["att"]) for r in clean) if len(clean) == len(args.seeds) else None
        rows.append([label, "clean", "–", att_cell(clean, None)])
        ratios = {"undefended": [], **{name: [] for name in defenses}}
        gain_row = [label]
        for spec, attack in attacks.items():
            undefended = run_grid(store, [city], [controller], args.seeds, attacks=[attack], run=run, progress=run)
            rows.append([label, "undefended", spec, att_cell(undefended, clean_att)])
            ratios["undefended"].append(ratio(undefended, clean_att) if len(undefended) == len(args.seeds) else None)
            if spec == args.attacks[0]:
                gain_row.append(gain_cell(undefended))
            for name, defense in defenses.items():
                defended = run_grid(store, [city], [controller], args.seeds, attacks=[attack], defenses=[defense],
                                    run=run, progress=run)  # fmt: skip
                rows.append([label, name, spec, att_cell(defended, clean_att)])
                ratios[name].append(ratio(defended, clean_att) if len(defended) == len(args.seeds) else None)
                if spec == args.attacks[0]:
                    gain_row.append(gain_cell(defended))
        gains.append(gain_row)
        means = {name: (statistics.fmean(v) if v and None not in v else None) for name, v in ratios.items()}
        summary.append([label, *(f"{means[n]:.3f}" if means[n] is not None else "–" for n in means)])
        curves[label] = {"undefended": means["undefended"], "target": means.get("target oracle"),
                         "shots": {0: means.get(f"{args.fewshot_from} oracle"),
                                   **{k: means.get(f"{args.fewshot_from} few-shot {k} oracle") for k in args.ks}}}  # fmt: skip
    command = " ".join(sys.argv[1:] if argv is None else argv)
    names = ["undefended", *defenses]
    lines = ["# Cross-city models in closed loop on held-out networks", "",
             f"Made by: `python scripts/cross_city_closed_loop.py {command}` (records of `{args.store}`).",
             f"Controller: {args.controller}" + (f" (zero-shot from {args.transfer_from} where a city has no checkpoint of "
                                                 "its own)" if args.transfer_from else "") + f"; seeds "
             f"{', '.join(map(str, args.seeds))}; ATT mean over seeds [95% Student t interval] (s), and / the clean ATT. MDRC with the "
             "oracle noise level unless marked blind. `target`: the network's own model (its clean episode of seed "
             f"{args.data_seed}, {TARGET_EPOCHS} epochs); `few-shot K`: the model named adapted on K decisions of that "
             f"episode ({FEWSHOT_STEPS} steps)." + (f" Rescaled in each network from {args.rescale_samples} clean decisions "
             f"of that episode (per-city scaling, weights zero-shot): {', '.join(args.rescaled)}." if args.rescaled else ""),
             "",
             "## Mean ATT / clean over the attacks", "",
             *markdown_table(["network", *names], summary), "",
             f"## Gain / spread of what the controller read under {args.attacks[0]} (per feature: "
             f"{', '.join(features or ['?'])})", "",
             "Gain: cov(read, clean) / var(clean), how much of the true state's variation reaches the controller; "
             "spread: std(read) / std(clean). Mean over the seeds whose records carry them (episodes run since "
             "these fields were added); `–`: none do.", "",
             *markdown_table(["network", *names], gains), "",
             "## Every cell", "",
             *markdown_table(["network", "defense", "attack", "ATT"], rows), ""]  # fmt: skip
    text = "\n".join(lines)
    if args.out is not None:
        write_text_atomic(args.out, text)
    if args.plot is not None and args.ks:
        plot_shots(args.plot, curves, list(args.ks), args.fewshot_from)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
