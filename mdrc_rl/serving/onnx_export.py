"""The recovery model for edge runtimes: the denoiser as two ONNX graphs, the rest as a JSON the sampler reads.

A sampler calls the denoiser at every step with the same condition (history, previous phase, valid channels), so
the network is exported as the two halves :class:`~mdrc_rl.diffusion.ConditionalDenoiser` already has:

- ``condition.onnx``: ``history`` (B, H, 12, F), ``phase`` (B, 8), ``valid`` (B, 12) -> the attention keys and
  values, the phase embedding and the valid mask (once per recovery);
- ``step.onnx``: ``x_t`` (B, 12, F), ``t`` (B,) int64 and the condition's outputs -> the predicted noise (B, 12, F)
  (once per sampler step).

``recovery.json`` holds what the sampler needs beyond the network: the features, the schedule (its name, T and
the cumulative alphas), the data scaling, the x_0 bound, the noise-level constant, the sizes, the sha256 of the
checkpoint exported, and the largest difference from torch measured at export. The batch dimension is dynamic;
the files are written into a fresh folder renamed into place, so an export appears whole or not at all.

The runtime side is :mod:`mdrc_rl.diffusion.onnx_backend` (:func:`load_onnx_recovery`, :class:`OnnxDenoiser`):
a :class:`~mdrc_rl.diffusion.recovery.DiffusionRecovery` whose denoiser runs in onnxruntime, the same samplers,
RePaint and noise estimate on either backend; any defense takes an export folder as its ``model``.

Examples:
    >>> import tempfile
    >>> from mdrc_rl.diffusion.checkpoint import load_recovery
    >>> folder = export_onnx("jinan_2", tempfile.mkdtemp() + "/jinan_2")["folder"]  # doctest: +SKIP
    >>> load_onnx_recovery(folder).features  # doctest: +SKIP
    ('pressure', 'running')
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import warnings
from pathlib import Path

import torch
from torch import nn

from mdrc_rl.diffusion.checkpoint import load_recovery, recovery_path
from mdrc_rl.diffusion.onnx_backend import (
    FORMAT,
    FORMAT_VERSION,
    OnnxDenoiser,
    is_export,
    load_onnx_recovery,
    read_export,
)
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.io import write_json_atomic

__all__ = ["FORMAT_NAMES", "TOLERANCE", "OnnxDenoiser", "export_onnx", "load_onnx_recovery", "read_export"]

#: What ``mdrc export --format`` takes.
FORMAT_NAMES = ("onnx",)
#: ONNX opset of the export (attention as plain MatMul/Softmax at 18).
OPSET = 18
#: The largest absolute difference allowed between onnxruntime and torch for the noise predicted from the same
#: inputs (float32 kernels in another order; measured 1e-6 to 5e-6 on the shipped models, batches 1-196).
TOLERANCE = 1e-4
CONDITION_INPUTS = ("history", "phase", "valid")
CONDITION_OUTPUTS = ("k", "v", "phase_embedding", "valid_out")
STEP_INPUTS = ("x_t", "t", "k", "v", "phase_embedding", "valid")


class _Condition(nn.Module):
    def __init__(self, denoiser) -> None:
        super().__init__()
        self.denoiser = denoiser

    def forward(self, history, phase, valid):
        c = self.denoiser.condition(history, phase, valid)
        return c["k"], c["v"], c["phase"], c["valid"]


class _Step(nn.Module):
    def __init__(self, denoiser) -> None:
        super().__init__()
        self.denoiser = denoiser

    def forward(self, x_t, t, k, v, phase_embedding, valid):
        return self.denoiser.forward_conditioned(x_t, t, {"k": k, "v": v, "phase": phase_embedding, "valid": valid})


def _probe(model: DiffusionRecovery, batch: int, seed: int = 0) -> tuple:
    """Inputs of the shapes the model takes (the phase one-hot, some channels missing), seeded."""
    d = model.denoiser
    g = torch.Generator().manual_seed(seed)
    history = torch.randn(batch, d.history, 12, d.n_features, generator=g)
    phase = torch.nn.functional.one_hot(torch.randint(0, d.n_phases, (batch,), generator=g), 8).float()
    valid = (torch.rand(batch, 12, generator=g) > 0.2).float()
    x_t = torch.randn(batch, 12, d.n_features, generator=g)
    t = torch.randint(0, model.diffusion_steps, (batch,), generator=g)
    return history, phase, valid, x_t, t


def export_onnx(model: str | Path, out: str | Path, check_batches: tuple[int, ...] = (1, 12, 196)) -> dict:
    """Export a recovery model (a checkpoint file or a shipped model's name) to the folder ``out``.

    The export is checked before it is kept: onnxruntime and torch predict the noise of ``check_batches`` probe
    batches (seeded random states, some channels missing); a difference above :data:`TOLERANCE` refuses it.

    Returns:
        The ``recovery.json`` content, with ``folder``: where it was written.

    Raises:
        ValueError: the model cannot be read (see :func:`~mdrc_rl.diffusion.checkpoint.load_recovery`), ``out``
            exists and is not a folder of an earlier export, or the exported graphs disagree with torch.
    """
    from mdrc_rl.runs.store import checkpoint_sha256

    source = recovery_path(str(model)) if isinstance(model, str) else Path(model)
    if is_export(source):
        raise ValueError(f"{model} is an ONNX export already; export the checkpoint it was made from")
    recovery = load_recovery(source).eval()
    out = Path(out)
    if out.exists() and not (out / "recovery.json").is_file():
        raise ValueError(f"{out} exists and is not an earlier ONNX export (no recovery.json); give a new folder")
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        _write_graphs(recovery, tmp)
        meta = _metadata(recovery, str(model), checkpoint_sha256(source))
        meta["max_abs_difference"] = max(_difference(recovery, tmp, b) for b in check_batches)
        if not meta["max_abs_difference"] <= TOLERANCE:
            raise ValueError(f"the ONNX export of {model} differs from torch by {meta['max_abs_difference']:.3g} "
                             f"(> {TOLERANCE}); not written")  # fmt: skip
        write_json_atomic(tmp / "recovery.json", meta)
        old = out.with_name(f"{out.name}.old-{os.getpid()}")
        if out.exists():
            os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {**meta, "folder": str(out)}


def _write_graphs(recovery: DiffusionRecovery, folder: Path) -> None:
    history, phase, valid, x_t, t = _probe(recovery, 4)
    d = recovery.denoiser
    batch = torch.export.Dim("batch", min=1, max=65536)
    with torch.no_grad():
        context = d.condition(history, phase, valid)
    with torch.no_grad(), _quiet_exporter():
        torch.onnx.export(_Condition(d).eval(), (history, phase, valid), str(folder / "condition.onnx"), dynamo=True, opset_version=OPSET,
                          input_names=list(CONDITION_INPUTS), output_names=list(CONDITION_OUTPUTS), verbose=False, external_data=False,
                          dynamic_shapes={name: {0: batch} for name in CONDITION_INPUTS})  # fmt: skip
        args = (x_t, t, context["k"], context["v"], context["phase"], context["valid"])
        torch.onnx.export(_Step(d).eval(), args, str(folder / "step.onnx"), dynamo=True, opset_version=OPSET,
                          input_names=list(STEP_INPUTS), output_names=["eps"], verbose=False, external_data=False,
                          dynamic_shapes={name: {0: batch} for name in STEP_INPUTS})  # fmt: skip


@contextlib.contextmanager
def _quiet_exporter():
    """The exporter's own chatter off: its progress lines (stdout), its log of absent optional libraries, and the
    deprecation warnings of torch's internals it triggers; errors still propagate."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore", (FutureWarning, DeprecationWarning, UserWarning))
            yield
    finally:
        logger.setLevel(level)


def _metadata(recovery: DiffusionRecovery, model: str, sha256: str) -> dict:
    import onnx

    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": model,
        "checkpoint_sha256": sha256,
        **recovery.config(),
        "alphas_cumprod": [float(a) for a in recovery.schedule.alphas_cumprod],
        "feature_mean": [float(m) for m in recovery.feature_mean],
        "scale": float(recovery.scale),
        "clean_change_ms": float(recovery.clean_change_ms),
        "sample_clip": float(recovery.sample_clip) if torch.isfinite(recovery.sample_clip) else None,
        "opset": OPSET,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "tolerance": TOLERANCE,
    }


def _difference(recovery: DiffusionRecovery, folder: Path, batch: int) -> float:
    """The largest |onnxruntime - torch| of the predicted noise for a probe batch."""
    history, phase, valid, x_t, t = _probe(recovery, batch, seed=batch)
    onnx_denoiser = OnnxDenoiser(folder, recovery.config()["denoiser"])
    with torch.no_grad():
        ref = recovery.denoiser.forward_conditioned(x_t, t, recovery.denoiser.condition(history, phase, valid))
    got = onnx_denoiser.forward_conditioned(x_t, t, onnx_denoiser.condition(history, phase, valid))
    return float((got - ref).abs().max())
