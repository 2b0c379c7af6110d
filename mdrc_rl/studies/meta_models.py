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


def meta_model(store: ResultStore, method: str, sources: list, seed: int, config_kwargs: dict, progress: bool = True,
               train: bool = True) -> Path:  # fmt: skip
    """A Reptile (``method="reptile"``) or pooled (``"pooled"``) model of the source cities' recordings of ``seed``."""
    recordings = [city_recording(store, s, seed, progress, collect=train) for s in sources]
    label = f"{method}__{'+'.join(scenario_label(s) for s in sources)}"
    return meta_model_of(store, method, recordings, config_kwargs, label, progress, train)


def meta_model_of(store: ResultStore, method: str, data: list[tuple[dict, Path]], config_kwargs: dict, label: str,
                  progress: bool = True, train: bool = True) -> Path:  # fmt: skip
    """A Reptile, pooled or FOMAML model of prepared sources: ``(identity, path)`` per city (a recording or a buffer)."""
    import tempfile

    from mdrc_rl.trainers.meta_run import META_TRAINERS
    from mdrc_rl.trainers.reptile import ReptileConfig

    probe = ReptileConfig(data=[str(p) for _, p in data], **{**PUBLISHED_META, **config_kwargs})
    key = {"method": method, "sources": [identity for identity, _ in data], "settings": _settings(probe)}

    def fit():
        with tempfile.TemporaryDirectory() as out:
            cfg = dataclasses.replace(probe, out_dir=out, logger="none", progress=progress)
            trainer = META_TRAINERS[method](cfg)
            trainer.train()
            return trainer.trained_model(), trainer.provenance()

    return train_artefact(store, key, label, fit, train)


def target_model(store: ResultStore, target, seed: int, config_kwargs: dict, progress: bool = True, train: bool = True) -> Path:
    """The single-city model trained on the target's own recording of ``seed`` (the upper reference)."""
    import tempfile

    from mdrc_rl.trainers.recovery_trainer import RecoveryTrainConfig, RecoveryTrainer

    rec, path = city_recording(store, target, seed, progress, collect=train)
    probe = RecoveryTrainConfig(data=str(path), **{**PUBLISHED_TARGET, **config_kwargs})
    key = {"method": "target", "sources": [rec], "settings": _settings(probe)}

    def fit():
        with tempfile.TemporaryDirectory() as out:
            run = dataclasses.replace(probe, out_dir=out, name=scenario_label(target), logger="none", progress=progress)
            trainer = RecoveryTrainer(run)
            trainer.train()
            return trainer.trained_model(), trainer.provenance()

    return train_artefact(store, key, f"target__{scenario_label(target)}", fit, train)


def few_shot_model(store: ResultStore, base: Path | str, target, seed: int, fewshot_kwargs: dict, progress: bool = True,
                   train: bool = True) -> Path:  # fmt: skip
    """``base`` adapted on K samples of the target's recording of ``seed``; ``base="scratch"``: from a fresh model."""
    rec, path = city_recording(store, target, seed, progress, collect=train)
    return few_shot_model_of(store, base, rec, path, fewshot_kwargs, scenario_label(target), train)


def few_shot_model_of(store: ResultStore, base: Path | str, identity: dict, path: Path, fewshot_kwargs: dict, city: str,
                      train: bool = True) -> Path:  # fmt: skip
    """``base`` adapted on K samples of prepared target data (``identity`` keys it, ``path`` holds it)."""
    from mdrc_rl.collectors.buffers import load_training_data
    from mdrc_rl.diffusion.checkpoint import load_recovery
    from mdrc_rl.trainers.denoiser_settings import DenoiserSettings, new_model
    from mdrc_rl.trainers.fewshot import FewShotConfig, FewShotFinetuner, few_shot_samples
    from mdrc_rl.trainers.recovery_trainer import data_scaling, training_windows

    config = FewShotConfig(**fewshot_kwargs)
    base_id = "scratch" if base == "scratch" else checkpoint_sha256(base)
    key = {"method": "few_shot", "base": base_id, "target": identity,
           "settings": _without_what_older_code_lacked(dataclasses.asdict(config), averaged=False)}  # fmt: skip
    name = "scratch" if base == "scratch" else Path(base).stem.split("--")[0]

    def fit():
        data = load_training_data(path)
        if base == "scratch":
            windows = training_windows(few_shot_samples(data, config), config.history, config.window, config.samples)
            model = new_model(DenoiserSettings(seed=config.seed), data["features"], data_scaling(windows["states"], windows["valid"]))
        else:
            model = load_recovery(base)
        tuner = FewShotFinetuner(model, data, config)
        adapted = tuner.finetune()
        return adapted, {"adapted_from": base_id, **tuner.provenance()}

    return train_artefact(store, key, f"fewshot{config.samples}__{name}__{city}", fit, train)
