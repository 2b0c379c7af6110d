"""Recovery-model checkpoints: plain data read with ``weights_only=True``.

A checkpoint carries the format tag, the denoiser's settings, the schedule (name and T),
the observation layout (feature names, 12 channels) and the data scaling, so a model is
rebuilt exactly and never applied to a layout it was not trained on.

Examples:
    >>> import tempfile, pathlib
    >>> from mdrc_rl.diffusion import ConditionalDenoiser
    >>> from mdrc_rl.diffusion.recovery import DiffusionRecovery
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "rec.pt"
    >>> _ = save_recovery(DiffusionRecovery(ConditionalDenoiser(), ("pressure", "running")), path)
    >>> load_recovery(path, features=("pressure", "running")).schedule.name
    'paper'
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib import resources
from pathlib import Path

from mdrc_rl.diffusion.denoiser import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.io import load_plain
from mdrc_rl.trainers.checkpointing import torch_save_atomic

FORMAT = "mdrc_rl.recovery"
FORMAT_VERSION = 1
#: The recovery models that ship in the package, ``mdrc__<training city>.pt``.
RECOVERY_CHECKPOINT_DIR = Path(str(resources.files("mdrc_rl.transforms") / "checkpoints"))


def shipped_recovery(scenario: str) -> Path:
    """Where the shipped recovery model trained on ``scenario`` lives (it may not exist)."""
    return RECOVERY_CHECKPOINT_DIR / f"mdrc__{scenario}.pt"


def recovery_path(model: str) -> Path:
    """A shipped model's file for a city name, or the path itself.

    Examples:
        >>> recovery_path("jinan_2").name
        'mdrc__jinan_2.pt'
        >>> recovery_path("runs/recovery/x.pt").as_posix()
        'runs/recovery/x.pt'
    """
    candidate = Path(model)
    if candidate.suffix == ".pt" or candidate.exists():
        return candidate
    return shipped_recovery(model)


def recovery_dict(model: DiffusionRecovery, extra: dict | None = None) -> dict:
    """The checkpoint content of a recovery model (``extra``: provenance, training config)."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "n_channels": 12,
        **model.config(),
        "state_dict": model.state_dict(),
        "extra": dict(extra or {}),
    }


def save_recovery(model: DiffusionRecovery, path: str | Path, extra: dict | None = None) -> Path:
    """Write a recovery checkpoint atomically."""
    return torch_save_atomic(recovery_dict(model, extra), path)


def read_recovery(path: str | Path) -> dict:
    """Read and check a recovery checkpoint.

    Raises:
        ValueError: missing, corrupt, not plain data, or not an mdrc_rl recovery checkpoint.
    """
    data = load_plain(path, FORMAT, "recovery checkpoint")
    if data.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path} has recovery format version {data.get('format_version')!r}; expected {FORMAT_VERSION}")
    return data


def model_from_dict(data: dict) -> DiffusionRecovery:
    """Rebuild the model a checkpoint dict describes."""
    model = DiffusionRecovery(
        ConditionalDenoiser(**data["denoiser"]),
        features=data["features"],
        schedule=data["schedule"],
        diffusion_steps=data["diffusion_steps"],
    )
    model.load_state_dict(data["state_dict"])
    model.eval()
    return model


def load_recovery(path: str | Path, features: Sequence[str] | None = None) -> DiffusionRecovery:
    """Load a recovery model; with ``features``, refuse one trained on another layout.

    Raises:
        ValueError: see :func:`read_recovery`, or the layout does not match.
    """
    data = read_recovery(path)
    if features is not None and list(features) != list(data["features"]):
        raise ValueError(
            f"{path} was trained on features {data['features']}, but the env observes {list(features)}"
        )
    if data.get("n_channels") != 12:
        raise ValueError(f"{path} has {data.get('n_channels')} channels per intersection; expected 12")
    return model_from_dict(data)
