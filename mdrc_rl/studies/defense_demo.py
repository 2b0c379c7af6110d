"""The README's main job: MDRC at work on traffic its model never saw.

A recovery model trained on offline data of the city ``defense.model`` names (jinan_2,
collected with Advanced-MaxPressure; the shipped model, or retrained with ``retrain=true``)
is put in front of Advanced-MaxPressure on ``scenario`` (jinan_1) under the configured
attack (Gaussian noise of scale 3.5 by default). jinan_1 and jinan_2 share one road
network, so this shows a new demand, not a new city.
Three closed-loop episodes on the same seed: clean, attacked, attacked + MDRC. The ATTs go
in a table; one intersection's sensor values over time (clean, received, recovered) in a
PNG.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import MISSING

from mdrc_rl import keys
from mdrc_rl.configs.commands import Command, EpisodesCommand, group_defaults
from mdrc_rl.configs.groups import ControllerConfig
from mdrc_rl.io import write_json_atomic, write_text_atomic
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.studies.prose import phrase, prose

CONTROLLER = "advanced_max_pressure"


class TraceRecorder:
    """Keeps one intersection's clean, received and observed values at every decision."""

    def __init__(self, agent: int = 0) -> None:
        self.agent = agent
        self.rows: dict[str, list[torch.Tensor]] = {"clean": [], "received": [], "observed": []}

    def __call__(self, td) -> None:
        observed = td.get(keys.OBSERVATION)[self.agent]
        self.rows["observed"].append(observed.clone())
        self.rows["received"].append(td.get(keys.OBSERVATION_RECEIVED, observed)[self.agent].clone())
        self.rows["clean"].append(td.get(keys.OBSERVATION_CLEAN, observed)[self.agent].clone())

    def stacked(self) -> dict[str, torch.Tensor]:
        return {k: torch.stack(v) for k, v in self.rows.items()}  # (T, 12, F)


def plot_traces(traces: dict[str, torch.Tensor], features, valid: torch.Tensor, path: Path, title: str) -> Path:
    """Clean vs received vs recovered, for the two busiest existing channels of each feature."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mdrc_rl.layout import CHANNEL_NAMES

    clean = traces["clean"]
    busy = clean.abs().mean(dim=(0, 2)) * valid.float()
    channels = busy.argsort(descending=True)[:2].tolist()
    fig, axes = plt.subplots(len(features), len(channels), figsize=(12, 3.2 * len(features)), squeeze=False)
    minutes = torch.arange(clean.shape[0]) * 15 / 60
    for f, feature in enumerate(features):
        for c, channel in enumerate(channels):
            ax = axes[f, c]
            ax.plot(minutes, traces["received"][:, channel, f], color="tab:red", alpha=0.35, linewidth=0.8, label="received (attacked)")
            ax.plot(minutes, clean[:, channel, f], color="black", linewidth=1.2, label="clean")
            ax.plot(minutes, traces["observed"][:, channel, f], color="tab:blue", linewidth=1.0, label="recovered (MDRC)")
            ax.set_title(f"{feature}, channel {CHANNEL_NAMES[channel]}", fontsize=9)
            ax.set_xlabel("minutes")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_demo(cfg, command: str = "mdrc defense-demo") -> str:
    """Run the three episodes of a ``defense_demo`` config; write ``out_dir``/demo.md, .json and .png.

    The episodes always run (this is the demonstration, and it times the recovery); their
    records are written to the result store, replacing older ones of the same config.
    """
    from omegaconf import OmegaConf

    from mdrc_rl.diffusion.checkpoint import recovery_path
    from mdrc_rl.runs.grid import CODE_VERSION, episode_config, episode_label, run_config
    from mdrc_rl.runs.runner import machine_info
    from mdrc_rl.runs.store import ResultStore
    from mdrc_rl.trainers.recovery_run import train_recovery

    c = OmegaConf.to_container(cfg, resolve=True)
    progress, out_dir, store = bool(c["progress"]), Path(c["out_dir"]), ResultStore(c["store"])
    scenario, controller, seed = c["scenario"]["name"], c["controller"]["name"], c["seed"]
    defense, attack = dict(c["defense"]), dict(c["attack"])
    train_scenario = str(defense.get("model", "-"))
    if "model" in defense and (c["retrain"] or not recovery_path(train_scenario).exists()):
        # defense.model names the training city: train there (resuming a killed run).
        summary = train_recovery([f"scenario={train_scenario}", f"progress={str(progress).lower()}", "resume=true"])
        defense["model"] = summary["checkpoint"]
    model = recovery_path(str(defense.get("model", "-")))
    recorder = TraceRecorder()
    runs = []
    for label, a, d, hook in (("clean", None, None, None), (describe_attack(attack), attack, None, None),
                              (f"{describe_attack(attack)} + {defense['name'].upper()}", attack, defense, recorder)):  # fmt: skip
        config = episode_config(c["scenario"], controller, seed, a, d, c["env"])
        result = run_config(config, progress=progress, on_step=hook)
        store.put("episode", config, result, episode_label(config), CODE_VERSION, machine=machine_info())  # as the runner's records
        runs.append((label, result))

    traces = recorder.stacked()
    valid = traces["clean"].abs().sum(dim=(0, 2)) > 0
    features = tuple(runs[0][1].get("features", c["env"]["features"]))[:2]
    figure = plot_traces(traces, features, valid, out_dir / "demo_recovery.png",
                         f"{scenario}, intersection 0, {describe_attack(attack)}: model trained on {train_scenario} only")  # fmt: skip
    clean_att = runs[0][1]["att"]
    lines = prose("defense_demo", controller=controller, scenario=scenario, train_scenario=train_scenario, command=command, seed=seed, model=model.name, model_origin='retrained' if c['retrain'] else 'shipped', machine=platform.machine(), settings=_settings(defense), oracle_note=_oracle_note(defense), store=c['store'])
    table = []
    for label, r in runs:
        mae = f"{r['observed_mae']:.2f}" if "observed_mae" in r else "0"
        ms = f"{1e3 * r['defense_seconds_per_decision']:.1f}" if "defense_seconds_per_decision" in r else "–"
        table.append([label, f"{r['att']:.1f}", f"{r['att_bench']:.1f}", r["throughput"], f"{r['att'] / clean_att:.3f}", mae, ms])
    lines += markdown_table(["run", "ATT (s)", "ATT bench (s)", "throughput", "ATT / clean", "sensor MAE seen by the controller",
                             "recovery ms / decision"], table)  # fmt: skip
    lines += prose("defense_demo", "figure", figure=figure.name)
    text = "\n".join(lines) + "\n"
    write_json_atomic(out_dir / "demo.json", [dict(r, run=label) for label, r in runs])
    write_text_atomic(out_dir / "demo.md", text)
    return text


def describe_attack(attack: dict) -> str:
    """The attack's name in the demo's table.

    Examples:
        >>> describe_attack({"name": "gaussian", "scale": 3.5})
        'Gaussian 3.5'
    """
    from mdrc_rl.studies.attacks_report import describe

    return describe(attack)


def _oracle_note(defense: dict) -> str:
    """Says so when the defense is told the attack's noise level (an oracle setting).

    Examples:
        >>> print(_oracle_note({"name": "mdrc", "noise_std": "from_attack"}))
         (oracle: the defense is told the attack's noise level; `defense.noise_std=estimate` is the blind setting).
        >>> print(_oracle_note({"name": "mdrc", "noise_std": "estimate"}))
         (blind: the noise level is estimated every step).
    """
    noise = defense.get("noise_std")
    if noise == "from_attack":
        return " " + phrase("defense_demo", "oracle")
    if noise == "estimate":
        return " " + phrase("defense_demo", "blind")
    return "."


def _settings(defense: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in defense.items() if k != "name")


@dataclass
class DefenseDemoCommand(EpisodesCommand):
    """``mdrc defense-demo``: clean / attacked / attacked + defense on traffic the model never saw."""

    defaults: list[Any] = group_defaults(("scenario", "jinan_1"), ("controller", "advanced_max_pressure"),
                                    ("attack", "gaussian"), ("defense", "mdrc"))  # fmt: skip
    controller: ControllerConfig = MISSING
    seed: int = 0
    retrain: bool = False
    """Train the recovery model on the city ``defense.model`` names instead of loading the shipped one."""
    store: str = "runs/store"
    """Where the episode records go (git-ignored; the published copy's are in ``docs/results/store``)."""
    out_dir: str = "runs/demo"
    """Where demo.md, .json and the PNG go (git-ignored, so a fresh clone stays clean); the published copy
    is ``docs/results/demo``, made with ``out_dir=docs/results/demo store=docs/results/store``."""


COMMAND = Command("defense-demo", DefenseDemoCommand, run_demo, flags={"--scale": "attack.scale", "--train-scenario": "defense.model"})
