"""The recovery models of the meta-learning study, trained once and kept as store artefacts.

Every model is an artefact of a result store (``runs/store`` by default), keyed by what it
was trained on (the recordings' configs, which name city, controller with checkpoint hash,
seeds and features) and how (every training setting), so a rerun of ``mdrc meta-report``
trains nothing that exists, and a changed setting never reuses an old model.

- ``reptile``: :class:`~mdrc_rl.trainers.reptile.ReptileTrainer` on the source cities.
- ``pooled``: :class:`~mdrc_rl.trainers.pooled.PooledTrainer`, same sources and step budget.
- ``target``: the single-city trainer on the target city's own data (the upper reference).
- ``few-shot``: :class:`~mdrc_rl.trainers.fewshot.FewShotFinetuner` from a base model (or
  from a fresh model scaled on the K samples: ``scratch``) on K target samples.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from mdrc_rl.collectors.recordings import recording, recording_config
from mdrc_rl.runs.store import ResultStore, checkpoint_sha256
from mdrc_rl.scenarios.load import scenario_label

KIND = "recovery_model"
#: The code version of a trained model (the trainers' outputs): bump it in the change that alters them,
#: so the store computes the records older code made again instead of reusing them (``runs/store.py``).
CODE_VERSION = 1
#: Controller of every recording the study trains on (clean, one episode per seed).
RECORDED_BY = "advanced_max_pressure"
#: What the published studies' models were trained with, before training to convergence
#: (``docs/meta_learning.md``): every window trained on, no early stopping, the meta-trainers
#: saving theta itself. Their config_kwargs go over these, so a study that trains to
#: convergence says so (``val_fraction``, ``ema_decay``, ``patience``) and the published ones
#: keep their models (and store keys).
PUBLISHED_META = {"val_fraction": 0.0, "ema_decay": 0.0}
PUBLISHED_TARGET = {"val_fraction": 0.0}


def city_recording(store: ResultStore, city, seed: int, progress: bool = True, collect: bool = True) -> tuple[dict, Path]:
    """A city's clean recording config and file (collected into ``store`` when missing, unless not ``collect``)."""
    config = recording_config(city, RECORDED_BY, [seed])
    return config, recording(store, config, progress=progress, collect=collect)


#: Settings that change nothing without a validation split (``val_fraction=0``).
_VALIDATION_ONLY = ("val_fraction", "val_every", "val_metric", "patience", "min_delta")


def _without_what_older_code_lacked(out: dict, averaged: bool) -> dict:
    """``out`` without the convergence settings at the values older code trained with, so older keys hold.

    Older code had no validation split, and only the single-city trainer (``averaged``) had an average.
    """
    if not out.get("val_fraction"):
        for key in _VALIDATION_ONLY:
            out.pop(key, None)
    if not averaged and not out.get("ema_decay"):
        out.pop("ema_decay", None)
    return out


def _settings(config) -> dict:
    """The training settings that key a model (``scaling``, ``scale`` and the convergence settings only when not what older code did)."""
    from mdrc_rl.configs.training import RecoveryTrainConfig

    out = {k: v for k, v in dataclasses.asdict(config).items() if k not in ("data", "held_out", "out_dir", "name", "logger", "progress")}
    if out.get("scaling") == "shared":
        del out["scaling"]
    if out.get("scale", 0) is None:  # measured, as older code always did
        del out["scale"]
    return _without_what_older_code_lacked(out, averaged=isinstance(config, RecoveryTrainConfig))


def train_artefact(store: ResultStore, key: dict, label: str, fit, train: bool = True) -> Path:
    """The artefact of ``key``, trained with ``fit() -> (model, extra)`` when missing (unless ``train=False``)."""
    from mdrc_rl.diffusion.checkpoint import save_recovery

    found = store.artefact(KIND, key, CODE_VERSION)
    if found is not None:
        return found
    if not train:
        raise ValueError(f"model {label!r} is not in the model store {store.root}; run without render_only to train it")
    model, extra = fit()
    return store.put_artefact(KIND, key, lambda p: save_recovery(model, p, extra), label,
                              {"train_seconds": extra.get("train_seconds")}, code_version=CODE_VERSION)  # fmt: skip


#: The grid runner's task that trains one model (:func:`train_task`).
TRAIN_TASK = "mdrc_rl.studies.meta_models:train_task"


@dataclasses.dataclass(frozen=True)
class TrainJob:
    """One model to train: its key in the model store, its label, and what :func:`train_task` needs (the trainer,
    its settings, where the data lies: paths are no part of the key, which names the data by its content)."""

    key: dict
    label: str
    inputs: dict


def train_task(key: dict, inputs: dict) -> dict:
    """Train the model of a :class:`TrainJob` (in a worker of the grid runner): its checkpoint's bytes and summary."""
    import tempfile

    from mdrc_rl.diffusion.checkpoint import save_recovery

    model, extra = _FITS[inputs["trainer"]](inputs)
    with tempfile.TemporaryDirectory() as out:
        path = save_recovery(model, Path(out) / "model.pt", extra)
        return {"artefact": path.read_bytes(), "summary": {"train_seconds": extra.get("train_seconds")}}


def _fit_meta(inputs: dict):
    import tempfile

    from mdrc_rl.trainers.meta_run import META_TRAINERS
    from mdrc_rl.trainers.reptile import ReptileConfig

    with tempfile.TemporaryDirectory() as out:
        cfg = ReptileConfig(**{**inputs["config"], "out_dir": out, "logger": "none", "progress": inputs["progress"]})
        trainer = META_TRAINERS[inputs["method"]](cfg)
        trainer.train()
        return trainer.trained_model(), trainer.provenance()


def _fit_target(inputs: dict):
    import tempfile

    from mdrc_rl.trainers.recovery_trainer import RecoveryTrainConfig, RecoveryTrainer

    with tempfile.TemporaryDirectory() as out:
        run = RecoveryTrainConfig(**{**inputs["config"], "out_dir": out, "name": inputs["name"], "logger": "none",
                                     "progress": inputs["progress"]})  # fmt: skip
        trainer = RecoveryTrainer(run)
        trainer.train()
        return trainer.trained_model(), trainer.provenance()


def _fit_few_shot(inputs: dict):
    from mdrc_rl.collectors.buffers import load_training_data
    from mdrc_rl.diffusion.checkpoint import load_recovery
    from mdrc_rl.trainers.denoiser_settings import DenoiserSettings, new_model
    from mdrc_rl.trainers.fewshot import FewShotConfig, FewShotFinetuner, few_shot_samples
    from mdrc_rl.trainers.recovery_trainer import data_scaling, training_windows

    config, base = FewShotConfig(**inputs["config"]), inputs["base"]
    data = load_training_data(inputs["data"])
    if base == "scratch":
        windows = training_windows(few_shot_samples(data, config), config.history, config.window, config.samples)
        model = new_model(DenoiserSettings(seed=config.seed), data["features"], data_scaling(windows["states"], windows["valid"]))
    else:
        model = load_recovery(base)
    tuner = FewShotFinetuner(model, data, config)
    adapted = tuner.finetune()
    return adapted, {"adapted_from": inputs["base_id"], **tuner.provenance()}


_FITS = {"meta": _fit_meta, "target": _fit_target, "few_shot": _fit_few_shot}


def train_models(store: ResultStore, jobs: list[TrainJob], train: bool = True, progress: bool = True) -> list[Path]:
    """The model of each job, the missing ones trained as one grid on the runner (the backend
    :func:`~mdrc_rl.runs.runner.grid_settings` set: ``mdrc meta-report backend=local`` trains independent models
    at once), each written by the driver as a store artefact; unless ``train=False``, which refuses a missing one.

    Raises:
        ValueError: a model missing with ``train=False``, or a training that failed (after the runner's retries).
    """
    from mdrc_rl.runs.runner import Cell, current_settings, run_cells

    missing = [job for job in jobs if store.artefact(KIND, job.key, CODE_VERSION) is None]
    if missing and not train:
        raise ValueError(f"model {missing[0].label!r} is not in the model store {store.root}; run without render_only to train it")
    if missing:
        cells = [Cell(KIND, job.key, job.label, CODE_VERSION, TRAIN_TASK, job.inputs, artefact=True) for job in missing]
        report = run_cells(store, cells, progress=progress and len(cells) > 1, **current_settings())
        if report.failed:
            raise ValueError("training failed: " + report.summary())
    return [store.artefact(KIND, job.key, CODE_VERSION) for job in jobs]


def meta_model(store: ResultStore, method: str, sources: list, seed: int, config_kwargs: dict, progress: bool = True,
               train: bool = True) -> Path:  # fmt: skip
    """A Reptile (``method="reptile"``) or pooled (``"pooled"``) model of the source cities' recordings of ``seed``."""
    return train_models(store, [meta_job(store, method, sources, seed, config_kwargs, progress, train)], train, progress)[0]


def meta_job(store: ResultStore, method: str, sources: list, seed: int, config_kwargs: dict, progress: bool = True,
             train: bool = True) -> TrainJob:  # fmt: skip
    """The :class:`TrainJob` of :func:`meta_model` (the source recordings collected when missing, unless not ``train``)."""
    recordings = [city_recording(store, s, seed, progress, collect=train) for s in sources]
    return meta_job_of(method, recordings, config_kwargs, f"{method}__{'+'.join(scenario_label(s) for s in sources)}", progress)


def meta_job_of(method: str, data: list[tuple[dict, Path]], config_kwargs: dict, label: str, progress: bool = True) -> TrainJob:
    """A Reptile, pooled or FOMAML model of prepared sources: ``(identity, path)`` per city (a recording or a buffer)."""
    from mdrc_rl.trainers.reptile import ReptileConfig

    probe = ReptileConfig(data=[str(p) for _, p in data], **{**PUBLISHED_META, **config_kwargs})
    key = {"method": method, "sources": [identity for identity, _ in data], "settings": _settings(probe)}
    return TrainJob(key, label, {"trainer": "meta", "method": method, "config": dataclasses.asdict(probe), "progress": progress})


def meta_model_of(store: ResultStore, method: str, data: list[tuple[dict, Path]], config_kwargs: dict, label: str,
                  progress: bool = True, train: bool = True) -> Path:  # fmt: skip
    """The model of :func:`meta_job_of`, trained when missing (unless ``train=False``)."""
    return train_models(store, [meta_job_of(method, data, config_kwargs, label, progress)], train, progress)[0]


def target_model(store: ResultStore, target, seed: int, config_kwargs: dict, progress: bool = True, train: bool = True) -> Path:
    """The single-city model trained on the target's own recording of ``seed`` (the upper reference)."""
    return train_models(store, [target_job(store, target, seed, config_kwargs, progress, train)], train, progress)[0]


def target_job(store: ResultStore, target, seed: int, config_kwargs: dict, progress: bool = True, train: bool = True) -> TrainJob:
    """The :class:`TrainJob` of :func:`target_model`."""
    from mdrc_rl.trainers.recovery_trainer import RecoveryTrainConfig

    rec, path = city_recording(store, target, seed, progress, collect=train)
    probe = RecoveryTrainConfig(data=str(path), **{**PUBLISHED_TARGET, **config_kwargs})
    key = {"method": "target", "sources": [rec], "settings": _settings(probe)}
    return TrainJob(key, f"target__{scenario_label(target)}",
                    {"trainer": "target", "config": dataclasses.asdict(probe), "name": scenario_label(target), "progress": progress})  # fmt: skip


def few_shot_model(store: ResultStore, base: Path | str, target, seed: int, fewshot_kwargs: dict, progress: bool = True,
                   train: bool = True) -> Path:  # fmt: skip
    """``base`` adapted on K samples of the target's recording of ``seed``; ``base="scratch"``: from a fresh model."""
    return train_models(store, [few_shot_job(store, base, target, seed, fewshot_kwargs, progress, train)], train, progress)[0]


def few_shot_job(store: ResultStore, base: Path | str, target, seed: int, fewshot_kwargs: dict, progress: bool = True,
                 train: bool = True) -> TrainJob:  # fmt: skip
    """The :class:`TrainJob` of :func:`few_shot_model`."""
    rec, path = city_recording(store, target, seed, progress, collect=train)
    return few_shot_job_of(base, rec, path, fewshot_kwargs, scenario_label(target))


def few_shot_job_of(base: Path | str, identity: dict, path: Path, fewshot_kwargs: dict, city: str) -> TrainJob:
    """``base`` adapted on K samples of prepared target data (``identity`` keys it, ``path`` holds it)."""
    from mdrc_rl.trainers.fewshot import FewShotConfig

    config = FewShotConfig(**fewshot_kwargs)
    base_id = "scratch" if base == "scratch" else checkpoint_sha256(base)
    key = {"method": "few_shot", "base": base_id, "target": identity,
           "settings": _without_what_older_code_lacked(dataclasses.asdict(config), averaged=False)}  # fmt: skip
    name = "scratch" if base == "scratch" else Path(base).stem.split("--")[0]
    inputs = {"trainer": "few_shot", "config": dataclasses.asdict(config), "base": str(base), "base_id": base_id, "data": str(path)}
    return TrainJob(key, f"fewshot{config.samples}__{name}__{city}", inputs)


def few_shot_model_of(store: ResultStore, base: Path | str, identity: dict, path: Path, fewshot_kwargs: dict, city: str,
                      train: bool = True) -> Path:  # fmt: skip
    """The model of :func:`few_shot_job_of`, trained when missing (unless ``train=False``)."""
    return train_models(store, [few_shot_job_of(base, identity, path, fewshot_kwargs, city)], train)[0]
