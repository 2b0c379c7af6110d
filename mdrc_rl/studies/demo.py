"""The README's main job: the whole MDRC pipeline, ending on a road network no model saw.

1. **Collect** clean Advanced-MaxPressure episodes of three source cities on two networks
   (jinan_1 and jinan_2: one network; cologne8: another) and the target's few-shot episode
   (hangzhou_1, seed 100), each city in its own process, into ``runs/buffers/<city>/``.
2. **Meta-train** the denoiser with Reptile across the sources.
3. **Adapt** it on K = 100 target samples (25 minutes of hangzhou_1 traffic, seed 100).
4. **Closed loop** on hangzhou_1 (seed 0: never seen in training) with Advanced-MaxPressure:
   clean; Gaussian 3.5 and the 50% mask, each undefended, with the zero-shot model and with
   the few-shot model. A table, and a PNG of one intersection's clean / received / recovered
   sensor values under Gaussian 3.5 with the few-shot model.

Reruns reuse everything: the buffers skip episodes they have, models are store artefacts
keyed by their data and settings, episodes are store records.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

from mdrc_rl.configs.commands import Command
from mdrc_rl.configs.groups import EnvConfig
from mdrc_rl.io import write_json_atomic, write_text_atomic
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.studies.prose import prose

CONTROLLER = "advanced_max_pressure"


def _buffer_identity(path: Path) -> dict:
    from mdrc_rl.collectors.buffers import CityBuffer

    buffer = CityBuffer.open(path)
    return {"buffer": buffer.settings, "episodes": sorted(buffer.episodes())}


def run_meta_demo(cfg, command: str = "mdrc demo") -> str:
    """Run the pipeline of a ``demo`` config; write ``out_dir``/meta_demo.md, .json and .png; the table."""
    from omegaconf import OmegaConf

    from mdrc_rl.collectors.collect import collect
    from mdrc_rl.configs import option_from_spec
    from mdrc_rl.runs.grid import CODE_VERSION, episode_config, episode_label, run_config
    from mdrc_rl.runs.store import ResultStore
    from mdrc_rl.scenarios.load import scenario_label
    from mdrc_rl.studies.attacks_report import describe
    from mdrc_rl.studies.defense_demo import TraceRecorder, plot_traces
    from mdrc_rl.studies.meta_models import few_shot_model_of, meta_model_of

    c = OmegaConf.to_container(cfg, resolve=True)
    store, model_store, out_dir = ResultStore(c["store"]), ResultStore(c["model_store"]), Path(c["out_dir"])
    timings, start = {}, time.perf_counter()
    sources, target = list(c["sources"]), c["target"]
    seconds = c["env"]["episode_seconds"]
    collect(sources, CONTROLLER, [c["source_seed"]], episode_seconds=seconds, root=c["buffers"], workers=c["workers"],
            progress=c["progress"])  # fmt: skip
    collect([target], CONTROLLER, [c["data_seed"]], episode_seconds=seconds, root=c["buffers"], workers=1, progress=c["progress"])
    timings["collect"] = time.perf_counter() - start

    t = time.perf_counter()
    paths = [Path(c["buffers"]) / scenario_label(s) for s in sources]
    data = [(_buffer_identity(p), p) for p in paths]
    meta = meta_model_of(model_store, "reptile", data, {"meta_epochs": c["meta_epochs"]},
                         f"demo_reptile__{'+'.join(scenario_label(s) for s in sources)}", c["progress"])  # fmt: skip
    timings["meta_train"] = time.perf_counter() - t

    t = time.perf_counter()
    target_path = Path(c["buffers"]) / scenario_label(target)
    shot = {"samples": c["samples"], "steps": c["fewshot_steps"], "eval_seeds": [c["seed"]]}
    adapted = few_shot_model_of(model_store, meta, _buffer_identity(target_path), target_path, shot, scenario_label(target))
    timings["few_shot"] = time.perf_counter() - t

    t = time.perf_counter()
    models = {"zero-shot MDRC": str(meta), f"few-shot MDRC (K={c['samples']})": str(adapted)}
    rows, traces = [], None
    cells = [("clean", None, None)]
    for spec in c["attacks"]:
        cells += [(spec, None, "undefended"), *((spec, path, label) for label, path in models.items())]
    for spec, model, label in cells:
        attack = None if spec == "clean" else option_from_spec("attack", spec)
        defense = None if model is None else option_from_spec("defense", f"mdrc_paper:model={model}")
        config = episode_config(target, CONTROLLER, c["seed"], attack, defense, c["env"])
        recorder = TraceRecorder() if (traces is None and model == str(adapted) and attack and attack["name"] == "gaussian") else None
        result = store.get("episode", config, CODE_VERSION) if recorder is None else None
        if result is None:
            result = run_config(config, progress=c["progress"], on_step=recorder)
            store.put("episode", config, result, episode_label(config), CODE_VERSION)
        if recorder is not None:
            traces = (recorder.stacked(), result)
        rows.append({"attack": "clean" if attack is None else describe(attack), "defense": label or "none",
                     "att": result["att"], "recovery_ms": 1000 * result.get("defense_seconds_per_decision", 0.0)})  # fmt: skip
    timings["closed_loop"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - start

    clean = rows[0]["att"]
    figure = None
    if traces is not None:
        from mdrc_rl.envs import TrafficSignalEnv

        env = TrafficSignalEnv(target, episode_seconds=15)
        try:
            valid = env.valid[0]
        finally:
            env.close()
        figure = plot_traces(traces[0], c["env"]["features"], valid, out_dir / "meta_demo.png",
                             f"{scenario_label(target)}, intersection 0, Gaussian 3.5, few-shot MDRC")  # fmt: skip
    lines = prose("demo", sources=', '.join(scenario_label(s) for s in sources), target=scenario_label(target), command=command, machine=platform.machine(), python=platform.python_version(), controller=CONTROLLER, source_seed=c['source_seed'], meta_epochs=c['meta_epochs'], samples=c['samples'], minutes=f"{c['samples'] * 15 / 60:g}", data_seed=c['data_seed'], fewshot_steps=c['fewshot_steps'], seed=c['seed'])
    table = [[r["attack"], r["defense"], f"{r['att']:.1f}", f"{r['att'] / clean:.2f}",
              f"{r['recovery_ms']:.1f}" if r["defense"] not in ("none", "undefended") else "–"] for r in rows]  # fmt: skip
    lines += markdown_table(["attack", "defense", "ATT (s)", "/ clean", "recovery (ms / decision)"], table)
    lines += prose("demo", "timings", timings=", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    if figure is not None:
        lines += prose("demo", "figure", figure=figure.name)
    text = "\n".join(lines) + "\n"
    write_text_atomic(out_dir / "meta_demo.md", text)
    write_json_atomic(out_dir / "meta_demo.json", {"rows": rows, "timings": timings, "models": models})
    return text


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
    store: str = "runs/store"
    """Where the episode records go (git-ignored; the published copy's are in ``docs/results/store``)."""
    model_store: str = "runs/store"
    out_dir: str = "runs/demo"
    """Where meta_demo.md, .json and .png go (git-ignored, so a fresh clone stays clean); the published copy
    is ``docs/results/demo``, made with ``out_dir=docs/results/demo store=docs/results/store``."""
    progress: bool = True


COMMAND = Command("demo", DemoCommand, run_meta_demo)
