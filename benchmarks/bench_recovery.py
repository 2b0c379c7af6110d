"""Recovery time per control step (all intersections batched), side by side with its floor
and with a DDPM sampler run the reference way.

States are recorded from the scenario under Advanced-MaxPressure (see bench_attacks.py),
then corrupted: Gaussian noise of scale 3.5 for denoising, the 50% mask (W and E sensors
failed) for RePaint. For each scenario, alternating within every pass:

- ``denoise``: MDRCDefense with the shipped jinan_2 model, noise std 3.5, S DDIM steps;
- ``denoise floor``: S bare forward passes of the denoiser on the same batch;
- ``repaint``: MDRCDefense in inpaint mode (10 strided steps x U = 2 resamples);
- ``repaint floor``: the 20 bare forward passes RePaint makes;
- ``DDPM reference``: what the public reference code does per step: k ancestral DDPM steps
  (every step from k, k = the same start step) on 50 repeated copies of every state;
- ``denoise (onnxruntime)`` / ``repaint (onnxruntime)``: the same two defenses with the model's denoiser exported by
  ``mdrc export --format onnx`` and run in onnxruntime (one intra-op thread, as torch here); ``/ torch`` is their
  ratio to the torch rows;
- ``default (defense=mdrc)``: the deployable defense (blind, trust radius, empty start, conservation,
  stop-bar silence, floor, tail test, randomized steps), as ``defense=mdrc`` builds it, on its own model
  (``jinan_2_T150``, the same network as ``--model``'s) and the same noisy states, whose recording counts road flows;
  its ratio to ``denoise`` (the paper's oracle step) is issue 26's cost target (at most 3x).

The peak resident memory of the process is reported at the end (it includes SUMO's, from
the recording).

Usage:
    python benchmarks/bench_recovery.py --scenarios jinan_1 newyork_1 --out docs/results/bench_recovery.json
"""

from __future__ import annotations

import argparse
import platform
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_attacks import record_states  # noqa: E402

from mdrc_rl import keys  # noqa: E402
from mdrc_rl.configs import option_from_spec  # noqa: E402
from mdrc_rl.diffusion import ddpm_step  # noqa: E402
from mdrc_rl.diffusion.checkpoint import shipped_recovery  # noqa: E402
from mdrc_rl.envs import DEFAULT_FEATURES  # noqa: E402
from mdrc_rl.io import write_json_atomic, write_text_atomic  # noqa: E402
from mdrc_rl.serving.onnx_export import export_onnx, load_onnx_recovery  # noqa: E402
from mdrc_rl.transforms import GaussianNoiseAttack, MDRCDefense, SensorFailureAttack, load_recovery  # noqa: E402
from mdrc_rl.transforms.defense_factory import make_defense, recovery_of  # noqa: E402


def _flat(td):
    obs = td.get(keys.OBSERVATION)
    n = obs.shape[0]
    hist = obs.unsqueeze(1).expand(n, 4, *obs.shape[1:]).contiguous()
    return obs, hist, td.get(keys.PHASE), td.get(keys.VALID)


def floor(model, td, calls: int) -> None:
    obs, hist, phase, valid = _flat(td)
    t = torch.full((obs.shape[0],), 50, dtype=torch.long)
    with torch.no_grad():
        for _ in range(calls):
            model.denoiser(obs, t, hist, phase, valid)


def ddpm_reference(model, td, k: int, repeats: int = 50) -> None:
    obs, hist, phase, valid = _flat(td)
    rep = lambda x: x.repeat(repeats, *([1] * (x.dim() - 1)))  # noqa: E731
    x, hist, phase, valid = rep(model.to_model(obs)), rep(model.to_model(hist)), rep(phase), rep(valid)
    with torch.no_grad():
        for t in range(k, 0, -1):
            eps = model.denoiser(x, torch.full((x.shape[0],), t, dtype=torch.long), hist, phase, valid)
            x = ddpm_step(eps, x, t, model.schedule, torch.randn_like(x))
    model.from_model(x.view(repeats, -1, *x.shape[1:]).mean(0))


def timed(fn, states) -> float:
    start = time.perf_counter()
    for td in states:
        fn(td.clone())
    return (time.perf_counter() - start) / len(states)


def bench(scenario: str, decisions: int, repeats: int, steps: int, model_path: Path) -> list[dict]:
    states, _policies, n_agents = record_states(scenario, decisions, road_flows=True)
    model = load_recovery(model_path)
    noisy = [GaussianNoiseAttack(3.5, seed=i)(td.clone()) for i, td in enumerate(states)]
    masked = [SensorFailureAttack(("W", "E"))(td.clone()) for td in states]
    k = model.noise_step(3.5)
    denoise = MDRCDefense(model, mode="denoise", noise_std=3.5, steps=steps)
    repaint = MDRCDefense(model, mode="inpaint", repaint_steps=10, resamples=2)
    default = recovery_of(make_defense({**option_from_spec("defense", "mdrc"), "steps": steps}, DEFAULT_FEATURES))  # its own model
    with tempfile.TemporaryDirectory() as folder:
        export_onnx(model_path, Path(folder) / "model")
        onnx_model = load_onnx_recovery(Path(folder) / "model")  # the sessions hold the graphs: the files may go
    onnx_denoise = MDRCDefense(onnx_model, mode="denoise", noise_std=3.5, steps=steps)
    onnx_repaint = MDRCDefense(onnx_model, mode="inpaint", repaint_steps=10, resamples=2)
    methods = {
        "denoise": (lambda td: denoise._call(td), noisy),
        f"denoise floor ({steps} forwards)": (lambda td: floor(model, td, steps), noisy),
        "repaint": (lambda td: repaint._call(td), masked),
        "repaint floor (20 forwards)": (lambda td: floor(model, td, 20), masked),
        f"DDPM reference ({k} steps x 50 copies)": (lambda td: ddpm_reference(model, td, k), noisy[:2]),
        "default (defense=mdrc)": (lambda td: default._call(td), noisy),
        "denoise (onnxruntime)": (lambda td: onnx_denoise._call(td), noisy),
        "repaint (onnxruntime)": (lambda td: onnx_repaint._call(td), masked),
    }
    times = {name: [] for name in methods}
    for fn, data in methods.values():  # warm-up
        timed(fn, data[:1])
    for _ in range(repeats):
        for name, (fn, data) in methods.items():
            times[name].append(timed(fn, data))
    rows = []
    for name, values in times.items():
        ms = 1e3 * statistics.median(values)
        rows.append({"scenario": scenario, "intersections": n_agents, "method": name, "ms": ms})
        print(f"{scenario:10s} {name:36s} {ms:9.2f} ms")
    by = {r["method"]: r["ms"] for r in rows}
    ref = by[f"DDPM reference ({k} steps x 50 copies)"]
    for r in rows:
        r["speedup_vs_ddpm_reference"] = ref / r["ms"]
    rows[0]["over_floor"] = by["denoise"] / by[f"denoise floor ({steps} forwards)"]
    rows[2]["over_floor"] = by["repaint"] / by["repaint floor (20 forwards)"]
    rows[5]["over_denoise"] = by["default (defense=mdrc)"] / by["denoise"]
    rows[6]["over_torch"] = by["denoise (onnxruntime)"] / by["denoise"]
    rows[7]["over_torch"] = by["repaint (onnxruntime)"] / by["repaint"]
    return rows


def markdown(rows, command, threads, peak_mib) -> str:
    lines = [
        "# Recovery cost per control step",
        "",
        f"Made by: `{command}`. Machine: {platform.machine()}, 2 vCPUs, torch threads {threads},",
        f"Python {platform.python_version()}. Median over passes; every method on the same recorded",
        "states, alternating within each pass. Targets on this CPU: jinan_1 denoise <= 5 ms and",
        "RePaint <= 15 ms per step, >= 10x faster than the DDPM reference, <= 1.5x over the floor; the",
        "default defense (`defense=mdrc`) <= 3x the paper's oracle step (`denoise`, issue 26).",
        f"Peak resident memory of the whole benchmark process (SUMO recording included): {peak_mib:.0f} MiB.",
        "",
        "| scenario | N | method | ms / step | speed-up vs DDPM reference | over floor | / denoise | / torch |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        over, ratio, torch_ratio = (f"{r[k]:.2f}" if k in r else "" for k in ("over_floor", "over_denoise", "over_torch"))
        lines.append(f"| {r['scenario']} | {r['intersections']} | {r['method']} | {r['ms']:.2f} | {r['speedup_vs_ddpm_reference']:.1f} "
                     f"| {over} | {ratio} | {torch_ratio} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=["jinan_1", "newyork_1"])
    parser.add_argument("--decisions", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=4, help="S, DDIM steps of the denoising")
    parser.add_argument("--model", default=str(shipped_recovery("jinan_2")))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="docs/results/bench_recovery.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = [r for s in args.scenarios for r in bench(s, args.decisions, args.repeats, args.steps, Path(args.model))]
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    command = "python benchmarks/bench_recovery.py " + " ".join(argv if argv is not None else sys.argv[1:])
    write_json_atomic(args.out, {"machine": platform.machine(), "threads": args.threads, "peak_rss_mib": peak_mib, "rows": rows})
    write_text_atomic(args.out.replace(".json", ".md"), markdown(rows, command.strip(), args.threads, peak_mib))


if __name__ == "__main__":
    main()
