"""Half of a real signal's channels fail; MDRC recovers them zero-shot and few-shot beside zero-fill, hold and Kalman.

On the two UDOT logs vendored in ``mdrc_rl/data/real`` (``mdrc_rl/studies/real_trace.py`` says what each method does
and what the units are). Writes ``docs/results/real_trace.md``, ``.json`` and ``figures/real_trace.png``. Run:
    python scripts/real_trace.py [--random-seeds 5] [--model cross_city]
Takes about 2 minutes on 2 vCPUs (one torch thread), the few-shot settings chosen first on a development window of
6387 before both evaluation windows (``choose_few_shot``). ``--render-only``: the page and figure from the JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from mdrc_rl.collectors.buffers import load_training_data
from mdrc_rl.data import layout_phases
from mdrc_rl.diffusion.checkpoint import load_recovery, recovery_path
from mdrc_rl.io import write_json_atomic, write_text_atomic
from mdrc_rl.layout import CHANNEL_NAMES
from mdrc_rl.runs.intervals import mean_interval
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.studies import real_trace as rt
from mdrc_rl.studies.figures import save_figure

OUT = Path("docs/results/real_trace.md")
FIGURE = Path("docs/results/figures/real_trace.png")
#: Stored clean recordings (Advanced-MaxPressure, seed 0) whose ``running`` sets the matched scale.
SIMULATED = ("jinan_1__advanced_max_pressure__seeds0--08086ccfa7a272f1", "hangzhou_1__advanced_max_pressure__seeds0--8e621ec63306d85e",
             "cologne8__advanced_max_pressure__seeds0--d3004c8edcbf624a")  # fmt: skip
TRACES = ("udot_6387", "udot_7115")
#: Few-shot samples: K steps of 15 s before the failure (K = 100: 25 min, as for a simulated city); fewer if the past is shorter.
FEW_SHOT_K = 100
#: Few-shot settings tried on 6387's development window (``rt.load_trace("udot_6387_development")``); the one with
#: the lower 60 s MAE there (two approaches failed) is the one every few-shot column uses.
FEW_SHOT_CANDIDATES = {
    "plain (300 steps)": {},
    "validated (a held-out fifth of the K steps, weight average 0.9)": {"ema_decay": 0.9, "val_fraction": 0.2},
}


def choose_few_shot(recovery) -> dict:
    """Each candidate's 60 s MAE on the development window and the one chosen."""
    trace = rt.load_trace("udot_6387_development")
    past, evaluation = rt.step_sums(trace.past, rt.STEP_S), rt.step_sums(trace.evaluation, rt.STEP_S)
    failed = rt.failed_channels(trace.valid, "approaches", 0)
    scores = {}
    for label, settings in FEW_SHOT_CANDIDATES.items():
        adapted = rt.adapt(recovery, past, trace.valid, None, 1.0, min(FEW_SHOT_K, past.shape[0]), **settings)
        estimate = rt.mdrc(adapted, past, evaluation, failed, trace.valid, None, 1.0)
        scores[label] = rt.errors(rt.per_second(estimate), trace.evaluation, failed)[60][0]
    chosen = min(scores, key=scores.get)
    return {"windows": trace.windows, "mae_60s": scores, "chosen": chosen}


def simulated_running(store: Path) -> torch.Tensor:
    values = []
    for name in SIMULATED:
        data = load_training_data(store / "trajectories" / name)
        f = list(data["features"]).index("running")
        values.append(data["states"][..., f][:, :, data["valid"]].flatten())
    return torch.cat(values)


def run_trace(name: str, recovery, sim: torch.Tensor, random_seeds: int, few_shot: dict) -> dict:
    trace = rt.load_trace(name)
    past, evaluation = (
        rt.step_sums(trace.past, rt.STEP_S),
        rt.step_sums(trace.evaluation, rt.STEP_S),
    )
    warm = 20
    phases = None
    if trace.past_phases is not None:
        phases = torch.cat([layout_phases(trace.past_phases[:: rt.STEP_S], trace.signal),
                            layout_phases(trace.evaluation_phases[:: rt.STEP_S], trace.signal)])  # fmt: skip
    scale = rt.matched_scale(sim, past, trace.valid)
    k = min(FEW_SHOT_K, past.shape[0])
    started = time.perf_counter()
    adapted = rt.adapt(
        recovery,
        past,
        trace.valid,
        None if phases is None else phases[: past.shape[0]],
        1.0,
        k,
        **FEW_SHOT_CANDIDATES[few_shot["chosen"]],
    )
    adapt_seconds = time.perf_counter() - started
    failures = [("two approaches (W, E)", "approaches", 0)] + [
        (f"random half, seed {s}", "random", s) for s in range(random_seeds)
    ]
    out = {"windows": trace.windows, "valid": int(trace.valid.sum()), "matched_scale": scale, "few_shot_k": k,
           "adapt_seconds": adapt_seconds, "past_step_mean": float(past[:, trace.valid].mean()),
           "past_step_p95": float(past[:, trace.valid].quantile(0.95)), "failures": []}  # fmt: skip
    recent = None if phases is None else phases[-(warm + evaluation.shape[0]) :]  # the phases of the steps MDRC sees
    for label, kind, seed in failures:
        failed = rt.failed_channels(trace.valid, kind, seed)
        estimates = {
            "unrecovered / zero-fill": torch.zeros_like(evaluation),
            "hold": rt.hold(past, evaluation.shape[0]),
            "Kalman": rt.kalman(past, evaluation, failed, trace.valid),
            "MDRC zero-shot": rt.mdrc(
                recovery, past, evaluation, failed, trace.valid, recent, 1.0, warm, seed
            ),
            "MDRC zero-shot, matched scale": rt.mdrc(
                recovery, past, evaluation, failed, trace.valid, recent, scale, warm, seed
            ),
            "MDRC few-shot": rt.mdrc(
                adapted, past, evaluation, failed, trace.valid, recent, 1.0, warm, seed
            ),
        }
        errors = {
            m: rt.errors(rt.per_second(e), trace.evaluation, failed) for m, e in estimates.items()
        }
        out["failures"].append({"label": label, "kind": kind, "seed": seed, "failed": [CHANNEL_NAMES[c] for c in failed.nonzero().flatten()],
                                "errors": {m: {str(b): list(v) for b, v in e.items()} for m, e in errors.items()},
                                "series": {m: e[:, failed].tolist() for m, e in estimates.items()} if kind == "approaches" else None,
                                "measured": evaluation[:, failed].tolist() if kind == "approaches" else None})  # fmt: skip
    return out


def render(results: dict, command: str, sim: dict, seconds: float, few_shot: dict) -> str:
    lines = [
        "# Failed channels of real controller logs, recovered",
        "",
        f"Made by: `{command}` (`mdrc_rl/studies/real_trace.py`; the logs are those vendored in `mdrc_rl/data/real/`, with",
        "their provenance). The paper's real-data experiment: half of a signal's measured movement channels fail when",
        "the evaluation window begins (two whole approaches, W and E, or half the channels drawn at random, five draws)",
        "and stay failed to its end; each method estimates their counts from the past and the working channels as they",
        "arrive. **unrecovered / zero-fill**: a failed loop reads 0 (the two are the same here). **hold**: each channel's",
        "last 15 s before the failure. **Kalman**: a random walk over the 12 channels, its noise fitted on the past window",
        "(the cross-channel covariance is what lets working channels inform failed ones). **MDRC zero-shot**: the shipped",
        "cross-city model (`cross_city`, trained on simulated networks only, none of them these intersections), RePaint",
        "with `repaint_eta=0.0, resamples=1`, 10 steps, the mean of 8 samples, conditioned on its own last 4 recovered",
        "states and, on 7115, the phase in green (6387's log has no phase events: no phase). **MDRC few-shot**: the same",
        "model adapted on the last K steps of the past window (25 min on 6387; all 40 steps, 10 min, on 7115) with the",
        f"simulated cities' few-shot finetuner, {few_shot['chosen']}. Only past observations are used: nothing is fitted",
        "on an evaluation window, and the few-shot settings were chosen on a **development window** of 6387",
        f"(evaluation {few_shot['windows'][1]}, past {few_shot['windows'][0]}; two approaches failed), before and",
        "disjoint from both evaluation windows: 60 s MAE there "
        + "; ".join(f"{label} {mae:.2f}" for label, mae in few_shot["mae_60s"].items()) + ".",
        "",
        "**Units, plainly.** The model's features are `pressure` and `running` (vehicles moving on a lane at a decision, every",
        "15 s) of simulated lanes; a real log counts vehicles crossing detectors. The log is summed into the simulation's",
        "15 s steps and a count enters `running` unchanged (**scale 1**: one counted vehicle read as one running vehicle);",
        "`pressure`, which a log does not measure, is inpainted at every channel (and, for the few-shot samples, is the",
        "zero-shot model's own inpainting of it). The two are different quantities: simulated `running` (clean",
        f"Advanced-MaxPressure episodes of jinan_1, hangzhou_1, cologne8) has mean {sim['mean']:.2f} and 95th percentile",
        f"{sim['p95']:.1f} per channel-step; the logs' 15 s counts are in the table below, several times larger",
        "on average. **matched scale** multiplies the counts by the ratio of the two means (fitted on the past window)",
        "before the model and divides after. Errors: MAE and RMSE of the failed channels' counts per bin against what their",
        "detectors measured, at 1 s (a step's estimate spread evenly over its seconds; 1 s counts are 0 or 1 in about 95%",
        "of cells, so at 1 s the zero-fill's MAE is near its floor), 10 s and 60 s. Random draws: the mean over the",
        "draws [95% Student t interval]. Machine: "
        f"{platform.machine()}, Python {platform.python_version()}, one torch thread; {seconds:.0f} s in all.",
        "",
        "| signal | past window | evaluation window | channels measured | 15 s count: mean, p95 | matched scale | few-shot K | adaptation (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        lines.append(f"| {name} | {r['windows'][0]} | {r['windows'][1]} | {r['valid']} | {r['past_step_mean']:.2f}, {r['past_step_p95']:.0f} | "
                     f"{r['matched_scale']:.3f} | {r['few_shot_k']} | {r['adapt_seconds']:.1f} |")  # fmt: skip
    for name, r in results.items():
        methods = list(r["failures"][0]["errors"])
        for group, pick in (("two approaches (W, E) failed", lambda f: f["kind"] == "approaches"),
                            ("half the channels failed at random", lambda f: f["kind"] == "random")):  # fmt: skip
            found = [f for f in r["failures"] if pick(f)]
            if not found:
                continue
            lines += [
                "",
                f"## {name}: {group}"
                + (
                    f" ({len(found)} draws)"
                    if len(found) > 1
                    else f": {', '.join(found[0]['failed'])}"
                ),
                "",
            ]
            head = ["method", *(f"{m} {b} s" for b in rt.BINS_S for m in ("MAE", "RMSE"))]
            rows = []
            for method in methods:
                cells = [method]
                for b in rt.BINS_S:
                    for i in (0, 1):
                        values = [f["errors"][method][str(b)][i] for f in found]
                        cells.append(
                            mean_interval(values, digits=3)
                            if len(values) > 1
                            else f"{values[0]:.3f}"
                        )
                rows.append(cells)
            lines += markdown_table(head, rows)
            best = {
                b: min(
                    methods,
                    key=lambda m: statistics.fmean(f["errors"][m][str(b)][0] for f in found),
                )
                for b in rt.BINS_S
            }
            lines += ["", "Lowest MAE: " + "; ".join(f"{b} s: {m}" for b, m in best.items()) + "."]
    lines += [
        "",
        f"![measured and recovered counts of the failed approaches, 60 s bins]({FIGURE.relative_to(OUT.parent).as_posix()})",
        "",
    ]
    return "\n".join(lines)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [
        (name, next(f for f in r["failures"] if f["kind"] == "approaches"))
        for name, r in results.items()
    ]
    width = max(len(f["failed"]) for _, f in rows)
    fig, axes = plt.subplots(
        len(rows), width, figsize=(2.4 * width, 2.4 * len(rows)), squeeze=False, sharey="row"
    )
    show = ("Kalman", "MDRC zero-shot", "MDRC few-shot")
    for i, (name, f) in enumerate(rows):
        measured = torch.tensor(f["measured"])
        per_min = 60 // rt.STEP_S
        for j in range(width):
            ax = axes[i][j]
            if j >= len(f["failed"]):
                ax.axis("off")
                continue
            n = measured.shape[0] // per_min * per_min
            ax.plot(
                measured[:n, j].reshape(-1, per_min).sum(1), color="black", lw=1.5, label="measured"
            )
            for m in show:
                series = torch.tensor(f["series"][m])[:n, j].reshape(-1, per_min).sum(1)
                ax.plot(series, lw=1, label=m)
            ax.set_title(f"{name} {f['failed'][j]}", fontsize=8)
            ax.set_xlabel("minute", fontsize=7)
            ax.tick_params(labelsize=6)
        axes[i][0].set_ylabel("vehicles / 60 s", fontsize=7)
    axes[0][0].legend(fontsize=6)
    save_figure(fig, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--random-seeds", type=int, default=5, help="draws of the random half of the channels"
    )
    parser.add_argument(
        "--model", default="cross_city", help="a shipped recovery model's name or a .pt path"
    )
    parser.add_argument("--store", type=Path, default=Path("docs/results/store"))
    parser.add_argument(
        "--render-only",
        action="store_true",
        help="the page and figure from the JSON of the last run",
    )
    args = parser.parse_args(argv)
    if args.render_only:
        data = json.loads(OUT.with_suffix(".json").read_text())
        plot(data["traces"], FIGURE)
        write_text_atomic(
            OUT, render(data["traces"], data["command"], data["simulated_running"], data["seconds"], data["few_shot"])
        )
        return 0
    if args.random_seeds < 2:
        parser.error(
            f"--random-seeds must be at least 2 (an interval needs two draws), got {args.random_seeds}"
        )
    torch.set_num_threads(1)
    started = time.perf_counter()
    recovery = load_recovery(recovery_path(args.model)).eval()
    sim = simulated_running(args.store)
    print("few-shot settings on the development window ...", flush=True)
    few_shot = choose_few_shot(recovery)
    results = {}
    for name in TRACES:
        print(f"{name} ...", flush=True)
        results[name] = run_trace(name, recovery, sim, args.random_seeds, few_shot)
    seconds = time.perf_counter() - started
    command = "python scripts/real_trace.py" + (
        ""
        if argv is None and len(sys.argv) == 1
        else " " + " ".join(sys.argv[1:] if argv is None else argv)
    )
    summary = {"mean": float(sim.mean()), "p95": float(sim.quantile(0.95))}
    write_json_atomic(OUT.with_suffix(".json"), {"command": command, "machine": platform.machine(), "seconds": seconds,
                                                 "simulated_running": summary, "few_shot": few_shot, "traces": results})  # fmt: skip
    plot(results, FIGURE)
    write_text_atomic(OUT, render(results, command, summary, seconds, few_shot))
    print(f"wrote {OUT} ({seconds:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
