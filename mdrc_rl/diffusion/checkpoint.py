"""Recovery-model checkpoints: plain data read with ``weights_only=True``.

A checkpoint carries the format tag, the denoiser's settings, the schedule (name and T),
the observation layout (feature names, 12 channels) and the data scaling, so a model is
rebuilt exactly and never applied to a layout it was not trained on.

A checkpoint file is untrusted input: every size setting is checked against
:data:`~mdrc_rl.diffusion.denoiser.SIZE_LIMITS` (and T against
:data:`MAX_DIFFUSION_STEPS`) before the model is built, and the weights must have exactly
the built model's keys and shapes and be finite. Anything else is a ``ValueError`` naming
the file and the field or parameter at fault.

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

from mdrc_rl.checkpoint_checks import check_size, load_weights, read_checkpoint_file
from mdrc_rl.diffusion.denoiser import ConditionalDenoiser, check_denoiser_settings
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.diffusion.schedules import SCHEDULES
from mdrc_rl.io import safe_name, torch_save_atomic

FORMAT = "mdrc_rl.recovery"
FORMAT_VERSION = 1
#: The command that writes recovery checkpoints (named in load errors).
WRITTEN_BY = "mdrc train-recovery"
#: Largest number of diffusion steps T a checkpoint may declare.
MAX_DIFFUSION_STEPS = 1000
#: Model entries that may be infinite: ``sample_clip`` is +inf when the sampler is unbounded.
MAY_BE_INFINITE = ("sample_clip",)
#: Keys every recovery checkpoint has.
REQUIRED_KEYS = (
    "format", "format_version", "n_channels", "features", "schedule", "diffusion_steps",
    "denoiser", "state_dict",
)  # fmt: skip
#: The recovery models that ship in the package, ``mdrc__<training city>.pt``.
RECOVERY_CHECKPOINT_DIR = Path(str(resources.files("mdrc_rl.diffusion") / "checkpoints"))


def shipped_recovery(scenario: str) -> Path:
    """Where the shipped recovery model trained on ``scenario`` lives (it may not exist).

    Raises:
        ValueError: ``scenario`` is not a plain file name (it would lie outside the package).
    """
    return RECOVERY_CHECKPOINT_DIR / f"mdrc__{safe_name(scenario, 'the shipped model name')}.pt"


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
    try:
        return shipped_recovery(model)
    except ValueError:  # a path, not a name: the loader says that nothing is there
        return candidate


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
    """Read a recovery checkpoint and check its format and settings (not yet its weights).

    Raises:
        ValueError: missing, empty, truncated, not a torch file, not plain data, not an
            mdrc_rl recovery checkpoint, another format version, or settings that are
            missing or out of range (see :func:`check_recovery_settings`).
    """
    data = read_checkpoint_file(path, FORMAT, "recovery checkpoint", WRITTEN_BY)
    if data.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path} has recovery format version {data.get('format_version')!r}; expected {FORMAT_VERSION}")
    check_recovery_settings(data, str(path))
    return data


def check_recovery_settings(data: dict, source: str = "recovery checkpoint") -> None:
    """Check a checkpoint dict's settings before anything is built from them.

    Args:
        data: The checkpoint dict.
        source: Where it was read (the file), for messages.

    Raises:
        ValueError: a missing key; ``n_channels`` not 12; ``features`` not 1 to 64 names;
            an unknown schedule; ``diffusion_steps`` not an int in [1,
            :data:`MAX_DIFFUSION_STEPS`]; denoiser settings with missing or unknown keys
            or sizes out of :data:`~mdrc_rl.diffusion.denoiser.SIZE_LIMITS`; or a
            denoiser whose ``n_features`` differs from the number of feature names.

    Examples:
        >>> from mdrc_rl.diffusion import ConditionalDenoiser
        >>> data = recovery_dict(DiffusionRecovery(ConditionalDenoiser(), ("pressure", "running")))
        >>> data["denoiser"]["hidden_dim"] = 999_999_999
        >>> check_recovery_settings(data, "m.pt")
        Traceback (most recent call last):
        ...
        ValueError: m.pt: denoiser settings hidden_dim=999999999 is out of range: expected an int in [1, 4096]
    """
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ValueError(f"{source} lacks the recovery checkpoint keys {missing}; it has {sorted(data)}")
    if data["n_channels"] != 12:
        raise ValueError(f"{source} has {data['n_channels']!r} channels per intersection; expected 12")
    features = data["features"]
    if not isinstance(features, list | tuple) or not 1 <= len(features) <= 64 or not all(isinstance(f, str) for f in features):
        raise ValueError(f"{source} features={features!r}: expected a list of 1 to 64 feature names")
    if data["schedule"] not in SCHEDULES:
        raise ValueError(f"{source} schedule={data['schedule']!r}: expected one of {SCHEDULES}")
    check_size(data["diffusion_steps"], "diffusion_steps", 1, MAX_DIFFUSION_STEPS, source)
    sizes = check_denoiser_settings(data["denoiser"], f"{source}: denoiser settings")
    if sizes["n_features"] != len(features):
        raise ValueError(
            f"{source}: denoiser settings n_features={sizes['n_features']} but {len(features)} "
            f"feature names {list(features)}"
        )


def model_from_dict(data: dict, source: str = "recovery checkpoint") -> DiffusionRecovery:
    """Rebuild the model a checkpoint dict describes, refusing weights that do not fit it.

    Args:
        data: The checkpoint dict (see :func:`recovery_dict`).
        source: Where it was read (the file), for messages.

    Raises:
        ValueError: settings out of range (see :func:`check_recovery_settings`, checked
            before the model is built); weights with missing or unknown entries, another
            shape than the model's, or NaN / infinite values.
    """
    check_recovery_settings(data, source)
    model = DiffusionRecovery(
        ConditionalDenoiser(**data["denoiser"]),
        features=data["features"],
        schedule=data["schedule"],
        diffusion_steps=data["diffusion_steps"],
    )
    load_weights(model, data["state_dict"], source, allow_inf=MAY_BE_INFINITE)
    if not float(model.scale) > 0:
        raise ValueError(f"{source}: parameter 'scale' is {float(model.scale)}; expected a positive data scale")
    model.eval()
    return model


def load_recovery(path: str | Path, features: Sequence[str] | None = None) -> DiffusionRecovery:
    """Load a recovery model; with ``features``, refuse one trained on another layout.

    Args:
        path: A checkpoint file, the name of a shipped model (``"jinan_2"``,
            ``"all_networks"``): what ``defense.model`` takes (:func:`recovery_path`), or the folder of an
            ONNX export (``mdrc export --format onnx``): the same model, its denoiser run by onnxruntime
            (:mod:`mdrc_rl.diffusion.onnx_backend`).
        features: The env's observed features; ``None``: not checked.

    Examples:
        >>> load_recovery("jinan_2").features
        ('pressure', 'running')

    Raises:
        ValueError: see :func:`read_recovery` and :func:`model_from_dict`, or the layout
            does not match.
    """
    path = recovery_path(str(path)) if isinstance(path, str) else path
    from mdrc_rl.diffusion.onnx_backend import (  # it imports this module's model class
        is_export,
        load_onnx_recovery,
    )

    if is_export(path):  # an `mdrc export --format onnx` folder: the denoiser in onnxruntime
        model = load_onnx_recovery(path)
        if features is not None and list(features) != list(model.features):
            raise ValueError(f"{path} was trained on features {list(model.features)}, but the env observes {list(features)}")
        return model
    data = read_recovery(path)
    if features is not None and list(features) != list(data["features"]):
        raise ValueError(
            f"{path} was trained on features {data['features']}, but the env observes {list(features)}"
        )
    return model_from_dict(data, str(path))
