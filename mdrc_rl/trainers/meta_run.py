"""``mdrc meta-train`` and ``mdrc finetune``: configs -> a meta-trained or adapted recovery model.

A source (or target) is given as a city (a bundled name, a city's files or an option of
``$MDRC_CONFIG_PATH``, with its settings as a spec as ``mdrc collect --scenarios`` takes it:
``my_city:unmappable=skip``) or as data (a buffer folder or a trajectory file). A city's data
is, in this order: its buffer ``<buffers>/<city>/`` when ``mdrc collect`` made one; else a
clean recording of ``collect_controller`` on ``collect_seeds`` from the store, recorded with
the city's settings (collected when missing, as ``mdrc train-recovery`` does).
"""

from __future__ import annotations

import dataclasses
import warnings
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
#: Below this many samples, few-shot adaptation made the defense worse than the zero-shot model on most networks
#: measured, and worse than no defense on some (docs/results/cross_city_fewshot.md).
FEW_SAMPLES = 100


def is_data(spec) -> bool:
    """Whether a source is given as data (an existing buffer folder or trajectory file), not as a city."""
    return isinstance(spec, str) and Path(spec).exists() and not spec.endswith((".sumocfg", ".net.xml"))


def source_city(spec: str, buffers: str | Path | None = None):
    """A source given as a city: its scenario as the trainers take it (:func:`scenario_setting`) from a scenario spec;
    a source given as data: the spec unchanged.

    A city with a buffer under ``buffers`` is read from it, so a setting the spec gives must be the buffer's.

    Raises:
        ValueError: a bad spec (unknown city or key, bad value), or a setting its buffer was not collected with.
    """
    from mdrc_rl.runs.config import scenario_from_spec

    if is_data(spec):
        return spec
    city = scenario_setting(scenario_from_spec(spec))
    given = [c.partition("=")[0] for c in spec.partition(":")[2].split(",") if c]
    buffer = None if buffers is None or not given else city_buffer(buffers, city)
    if buffer is not None:
        from mdrc_rl.collectors.buffers import CityBuffer
        from mdrc_rl.configs.groups import ScenarioConfig
        from mdrc_rl.runs.grid import resolve_scenario

        wanted, found = resolve_scenario(city), CityBuffer.open(buffer).settings["scenario"]
        differ = [k for k in given if wanted.get(k) != found.get(k)]
        if differ:
            had = ", ".join(f"{k}={found.get(k, getattr(ScenarioConfig(), k))!r}" for k in differ)
            raise ValueError(f"source {spec!r} is read from its buffer {buffer}, collected with {had}; collect it again "
                             f"with these settings (mdrc collect --scenarios {spec}) or leave them out")  # fmt: skip
    return city


def city_buffer(buffers: str | Path, scenario) -> Path | None:
    """The buffer ``mdrc collect`` made of a city under ``buffers``, or None."""
    buffer = Path(buffers) / scenario_label(scenario)
    return buffer if (buffer / "buffer.json").is_file() else None


def source_data(spec, buffers: str | Path, store: str | Path, controller: str, seeds: Sequence[int],
                progress: bool = True, env: Mapping | None = None) -> Path:  # fmt: skip
    """The data file or folder of one source: a path as given, the city's buffer, or a stored recording (``env``: its settings).

    ``spec`` is data, or a city as :func:`source_city` gives it (a name, or a mapping with its settings).
    """
    from mdrc_rl.collectors.recordings import recording, recording_config
    from mdrc_rl.runs.store import ResultStore

    if is_data(spec):
        return Path(spec)
    buffer = city_buffer(buffers, spec)
    if buffer is not None:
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
    cities = [source_city(str(s), where["buffers"]) for s in sources]  # every spec checked before any data is collected
    held_out = None if held_out is None else source_city(str(held_out), where["buffers"])
    data = [str(source_data(c, where["buffers"], where["store"], where["collect_controller"], where["collect_seeds"],
                            raw["progress"])) for c in cities]  # fmt: skip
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
    if config.samples < FEW_SAMPLES and config.steps > 0:
        warnings.warn(f"few-shot on {config.samples} decisions (< {FEW_SAMPLES}): on the networks measured, adapting on "
                      "this few made the defense worse than the model it starts from, and on some worse than no defense "
                      "(docs/results/cross_city_fewshot.md); compare both in closed loop before deploying the adapted one",
                      UserWarning, stacklevel=2)  # fmt: skip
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
