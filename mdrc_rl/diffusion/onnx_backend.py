"""The onnxruntime backend of a recovery model: the denoiser of an ONNX export (``mdrc export --format onnx``,
:mod:`mdrc_rl.serving.onnx_export`) behind the interface the samplers call.

An export is a folder of ``condition.onnx`` (once per recovery: the attention keys and values, the phase embedding),
``step.onnx`` (once per sampler step: the predicted noise) and ``recovery.json`` (the schedule, scaling, bound and
sizes). :func:`load_onnx_recovery` gives a :class:`~mdrc_rl.diffusion.recovery.DiffusionRecovery` whose denoiser
runs in onnxruntime; everything else (samplers, RePaint, the noise estimate) is the torch code. So
:func:`~mdrc_rl.diffusion.checkpoint.load_recovery`, and every defense's ``model=``, takes an export folder as it
takes a checkpoint. No gradients flow through it (an attacker's white-box gradients need the torch model).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from mdrc_rl.diffusion.recovery import DiffusionRecovery

#: The format of an export's ``recovery.json``.
FORMAT = "mdrc_rl.onnx_recovery"
FORMAT_VERSION = 1


def is_export(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding an export's ``recovery.json``."""
    return Path(path).is_dir() and (Path(path) / "recovery.json").is_file()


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
