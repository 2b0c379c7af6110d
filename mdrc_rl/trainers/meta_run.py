"""``mdrc meta-train`` and ``mdrc finetune``: configs -> a meta-trained or adapted recovery model.

A source (or target) is given as a city (a bundled name or a city's files) or as data (a
buffer folder or a trajectory file). A city's data is, in this order: its buffer
``<buffers>/<city>/`` when ``mdrc collect`` made one; else a clean recording of
``collect_controller`` on ``collect_seeds`` from the store (collected when missing, as
``mdrc train-recovery`` does).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from mdrc_rl.collectors.buffers import load_training_data
from mdrc_rl.io import safe_name
from mdrc_rl.runs.config import load_config
from mdrc_rl.scenarios.load import scenario_label, scenario_setting
from mdrc_rl.trainers.fewshot import FewShotConfig, FewShotFinetuner
from mdrc_rl.trainers.fomaml import FOMAMLTrainer
from mdrc_rl.trainers.loggers import finish_run
from mdrc_rl.trainers.pooled import PooledTrainer
from mdrc_rl.trainers.reptile import ReptileConfig, ReptileTrainer

#: What ``mdrc meta-train method=...`` trains with (same sources and settings; pooled spends Reptile's gradient steps).
META_TRAINERS = {"reptile": ReptileTrainer, "pooled": PooledTrainer, "fomaml": FOMAMLTrainer}


def source_data(spec, buffers: str | Path, store: str | Path, controller: str, seeds: Sequence[int],
                progress: bool = True, env: Mapping | None = None) -> Path:  # fmt: skip
    """The data file or folder of one source: a path as given, the city's buffer, or a stored recording (``env``: its settings)."""
    from mdrc_rl.collectors.recordings import recording, recording_config
    from mdrc_rl.runs.store import ResultStore

    if isinstance(spec, str) and Path(spec).exists() and not spec.endswith((".sumocfg", ".net.xml")):
        return Path(spec)
    buffer = Path(buffers) / scenario_label(spec)
    if (buffer / "buffer.json").is_file():
        return buffer
    config = recording_config(spec, controller, list(seeds), env=env)
    return recording(ResultStore(store), config, progress=progress)


def _split(cfg: DictConfig | Sequence[str], command: str) -> dict:
    if not isinstance(cfg, DictConfig):
        cfg = load_config(command, cfg)
    return OmegaConf.to_container(cfg, resolve=True)


def meta_train(cfg: DictConfig | Sequence[str]) -> dict:
    """Meta-train (or resume) across the source cities; write the model; a summary."""
    from mdrc_rl.diffusion.checkpoint import save_recovery, shipped_recovery

    raw = _split(cfg, "meta_train")
    safe_name(raw["name"], "name")  # before any data is collected: out_dir/<name>/ must stay in out_dir
    resume, ship = bool(raw.pop("resume")), bool(raw.pop("ship"))
    method = str(raw.pop("method"))
    if method not in META_TRAINERS:
        raise ValueError(f"unknown method {method!r}; expected one of {sorted(META_TRAINERS)}")
    where = {k: raw.pop(k) for k in ("buffers", "store", "collect_controller", "collect_seeds")}
    sources, held_out = list(raw.pop("sources")), raw.pop("held_out")
    if not sources:
        raise ValueError("meta-train needs --sources: two or more cities (names or files) or their data")
    data = [str(source_data(s, where["buffers"], where["store"], where["collect_controller"], where["collect_seeds"],
                            raw["progress"])) for s in sources]  # fmt: skip
    if held_out is not None:
        held_out = str(source_data(held_out, where["buffers"], where["store"], where["collect_controller"],
                                   where["collect_seeds"], raw["progress"]))  # fmt: skip
    fields = {f.name for f in dataclasses.fields(ReptileConfig)}
    config = ReptileConfig(**{k: v for k, v in raw.items() if k in fields and k not in ("data", "held_out")},
                           data=data, held_out=held_out)  # fmt: skip
    torch.set_num_threads(1)
    trainer = META_TRAINERS[method](config)
    history = trainer.train(resume=resume)
    model, extra = trainer.trained_model(), trainer.provenance()
    out = save_recovery(model, config.run_dir / f"mdrc__{config.name}.pt", extra)
    shipped = save_recovery(model, shipped_recovery(config.name), extra) if ship else None
    finish_run(trainer.logger, out, f"mdrc__{config.name}", {"meta_epochs": trainer.meta_epoch, "cities": trainer.cities})
    return {"checkpoint": str(out), "shipped": str(shipped) if shipped else None, "method": method, "cities": trainer.cities,
            "meta_epochs": trainer.meta_epoch, "train_seconds": trainer.train_seconds,
            **_stopping(extra["convergence"]), "last": history[-1] if history else None}  # fmt: skip


def finetune(cfg: DictConfig | Sequence[str]) -> dict:
    """Adapt a model to a target city on K samples; write the adapted model; a summary."""
    from mdrc_rl.diffusion.checkpoint import load_recovery, recovery_path, save_recovery

    raw = _split(cfg, "finetune")
    spec = scenario_setting(raw.pop("scenario"))
    city = scenario_label(spec)
    data = raw.pop("data")
    if data is None:
        data = source_data(spec, raw["buffers"], raw["store"], raw["collect_controller"], [raw["data_seed"]], raw["progress"],
                           raw.get("env"))  # fmt: skip
    target = load_training_data(data)
    if target["scenario"] != city:
        raise ValueError(f"data={data} holds {target['scenario']!r}, not the target {city!r}")
    model_path = recovery_path(str(raw["model"]))
    model = load_recovery(model_path)
    fields = {f.name for f in dataclasses.fields(FewShotConfig)}
    config = FewShotConfig(**{k: v for k, v in raw.items() if k in fields})
    torch.set_num_threads(1)
    tuner = FewShotFinetuner(model, target, config)
    adapted = tuner.finetune()
    out = Path(raw["out"] or Path(raw["out_dir"]) / f"{model_path.stem}__{city}__k{config.samples}.pt")
    extra = {"adapted_from": str(model_path), **tuner.provenance()}
    save_recovery(adapted, out, extra)
    return {"checkpoint": str(out), "from": str(model_path), **tuner.provenance()["few_shot"],
            "steps": config.steps, "train_seconds": tuner.seconds, **_stopping(extra["convergence"])}  # fmt: skip


def _stopping(convergence: dict) -> dict:
    """What a command's summary says of convergence: the best round, its metric, why training stopped."""
    return {"best_round": convergence["best_round"], "best": convergence["best"], "stopped": convergence["stopped"]}
