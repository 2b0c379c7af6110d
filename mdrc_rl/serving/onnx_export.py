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

:func:`load_onnx_recovery` rebuilds a :class:`~mdrc_rl.diffusion.recovery.DiffusionRecovery` whose denoiser runs in
onnxruntime (:class:`OnnxDenoiser`): the same samplers, RePaint and noise estimate, on either backend.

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
import json
import logging
import os
import shutil
import warnings
from pathlib import Path

import torch
from torch import nn

from mdrc_rl.diffusion.checkpoint import load_recovery, recovery_path
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.io import write_json_atomic

#: What ``mdrc export --format`` takes.
FORMAT_NAMES = ("onnx",)
FORMAT = "mdrc_rl.onnx_recovery"
FORMAT_VERSION = 1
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


class OnnxDenoiser(nn.Module):
    """The denoiser of an export run by onnxruntime, with :class:`~mdrc_rl.diffusion.ConditionalDenoiser`'s interface
    to the samplers (``condition``, ``forward_conditioned``, the sizes); no gradients.

    Args:
        folder: An export of :func:`export_onnx`.
        sizes: The denoiser's sizes (``recovery.json``'s ``denoiser``).
        threads: onnxruntime's intra-op threads (1: what the torch path runs with in the studies).
    """

    def __init__(self, folder: str | Path, sizes: dict, threads: int = 1) -> None:
        super().__init__()
        try:
            import onnxruntime
        except ImportError as err:
            raise ValueError("the ONNX backend needs onnxruntime: pip install 'mdrc_rl[export]'") from err
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
        folder = Path(folder)
        self._condition, self._step = (
            onnxruntime.InferenceSession(str(folder / name), options, providers=["CPUExecutionProvider"])
            for name in ("condition.onnx", "step.onnx")
        )
        self.n_features, self.history, self.n_phases = int(sizes["n_features"]), int(sizes["history"]), int(sizes["n_phases"])
        self.sizes = dict(sizes)

    def condition(self, history: torch.Tensor, phase: torch.Tensor, valid: torch.Tensor | None = None) -> dict:
        if history.shape[1:] != (self.history, 12, self.n_features):
            raise ValueError(f"expected history (B, {self.history}, 12, {self.n_features}), got {tuple(history.shape)}")
        if valid is None:
            valid = torch.ones(history.shape[0], 12)
        feed = {"history": history, "phase": phase[..., :8], "valid": valid}
        k, v, phase_embedding, valid_out = self._condition.run(None, {n: x.detach().float().contiguous().numpy() for n, x in feed.items()})
        return {"k": k, "v": v, "phase": phase_embedding, "valid": valid_out}

    def forward_conditioned(self, x_t: torch.Tensor, t: torch.Tensor, context: dict) -> torch.Tensor:
        if x_t.shape[1:] != (12, self.n_features):
            raise ValueError(f"expected x_t (B, 12, {self.n_features}), got {tuple(x_t.shape)}")
        feed = {"x_t": x_t.detach().float().contiguous().numpy(), "t": t.detach().long().expand(x_t.shape[0]).contiguous().numpy(),
                "k": context["k"], "v": context["v"], "phase_embedding": context["phase"], "valid": context["valid"]}  # fmt: skip
        return torch.from_numpy(self._step.run(None, feed)[0])

    def forward(self, x_t, t, history, phase, valid=None):
        return self.forward_conditioned(x_t, t, self.condition(history, phase, valid))


def read_export(folder: str | Path) -> dict:
    """``recovery.json`` of an export, checked (``ValueError``: not an export, or another format version)."""
    path = Path(folder) / "recovery.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{folder} is not an ONNX recovery export: {path} unreadable ({err})") from err
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format {meta.get('format')!r} v{meta.get('format_version')}, expected {FORMAT!r} v{FORMAT_VERSION}")
    for name in ("condition.onnx", "step.onnx"):
        if not (Path(folder) / name).is_file():
            raise ValueError(f"{folder}: {name} is missing; export again with `mdrc export --format onnx`")
    return meta


def load_onnx_recovery(folder: str | Path, threads: int = 1) -> DiffusionRecovery:
    """The recovery model of an export, its denoiser in onnxruntime (everything else is the torch code's)."""
    meta = read_export(folder)
    clip = meta["sample_clip"]
    model = DiffusionRecovery(OnnxDenoiser(folder, meta["denoiser"], threads), features=meta["features"], schedule=meta["schedule"],
                              diffusion_steps=meta["diffusion_steps"], feature_mean=torch.tensor(meta["feature_mean"]),
                              scale=meta["scale"], clean_change_ms=meta["clean_change_ms"],
                              sample_clip=float("inf") if clip is None else clip)  # fmt: skip
    expected = torch.tensor(meta["alphas_cumprod"])
    if not torch.allclose(model.schedule.alphas_cumprod.float(), expected, atol=1e-6):
        raise ValueError(f"{folder}: the schedule {meta['schedule']!r} (T={meta['diffusion_steps']}) of this code differs from the export's")
    return model.eval()
