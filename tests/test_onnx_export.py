"""``mdrc export --format onnx``: the denoiser in onnxruntime recovers what torch recovers, on recorded inputs.

The inputs are a recorded clean jinan_1 episode (the committed recording the studies train from): four recorded
states as the history, the next one as the truth, Gaussian noise of 3.5 on it for DDIM, the west and east sensors
missing for RePaint. Tolerance: the noise predicted by the two backends within ``TOLERANCE`` (1e-4), the recovered
states (sensor units) within 1e-3.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

pytest.importorskip("onnxruntime")

from mdrc_rl.collectors import load_training_data  # noqa: E402
from mdrc_rl.diffusion.checkpoint import load_recovery  # noqa: E402
from mdrc_rl.serving.onnx_export import TOLERANCE, export_onnx, load_onnx_recovery, read_export  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RECORDING = next(p for p in (REPO / "docs/results/store/trajectories").glob("jinan_1__advanced_max_pressure__seeds0--*") if p.is_dir())


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "jinan_2"
    meta = export_onnx("jinan_2", out)
    return out, meta


def _recorded(decisions=(20, 60, 120, 200)):
    data = load_training_data(RECORDING)
    states, phases = data["states"][0], data["phases"][0]  # (T, N, 12, F), (T, N, 8)
    hist = torch.cat([states[d - 4 : d].transpose(0, 1) for d in decisions])  # (len * N, 4, 12, F)
    truth = torch.cat([states[d] for d in decisions])
    phase = torch.cat([phases[d - 1] for d in decisions]).float()
    valid = data["valid"].repeat(len(decisions), 1).float()
    return hist, truth, phase, valid


def test_the_export_holds_what_the_sampler_needs_and_agreed_with_torch(exported):
    out, meta = exported
    assert sorted(p.name for p in out.iterdir()) == ["condition.onnx", "recovery.json", "step.onnx"]
    on_disk = read_export(out)
    assert on_disk == json.loads((out / "recovery.json").read_text()) and meta["folder"] == str(out)
    assert on_disk["features"] == ["pressure", "running"] and len(on_disk["alphas_cumprod"]) == on_disk["diffusion_steps"] + 1
    assert 0 < on_disk["max_abs_difference"] <= TOLERANCE and on_disk["checkpoint_sha256"]


def test_onnxruntime_recovers_what_torch_recovers_on_a_recorded_episode(exported):
    out, _ = exported
    torch_model, onnx_model = load_recovery("jinan_2"), load_onnx_recovery(out)
    hist, truth, phase, valid = _recorded()
    g = torch.Generator().manual_seed(0)
    noisy = truth + 3.5 * torch.randn(truth.shape, generator=g)
    with torch.no_grad():
        eps = torch_model.denoiser(noisy, torch.full((len(noisy),), 40), hist, phase, valid)
    assert float((onnx_model.denoiser(noisy, torch.full((len(noisy),), 40), hist, phase, valid) - eps).abs().max()) <= TOLERANCE
    for blind in (3.5, None):  # the oracle level, and the per-intersection estimate
        a = torch_model.denoise(noisy, hist, phase, valid, noise_std=blind)
        b = onnx_model.denoise(noisy, hist, phase, valid, noise_std=blind)
        assert float((a - b).abs().max()) <= 1e-3 and float((a - truth).abs().mean()) < float((noisy - truth).abs().mean())
    trusted = torch.ones(valid.shape, dtype=torch.bool)
    trusted[:, :6] = False  # the W and E sensors failed
    a = torch_model.inpaint(truth, trusted, hist, phase, valid, generator=torch.Generator().manual_seed(1))
    b = onnx_model.inpaint(truth, trusted, hist, phase, valid, generator=torch.Generator().manual_seed(1))
    assert float((a - b).abs().max()) <= 1e-3


def test_a_broken_or_foreign_export_is_refused(exported, tmp_path):
    out, _ = exported
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("mine")
    with pytest.raises(ValueError, match="is not an earlier ONNX export"):
        export_onnx("jinan_2", tmp_path / "junk")
    assert (tmp_path / "junk" / "x.txt").read_text() == "mine"  # nothing of the user's was touched
    with pytest.raises(ValueError, match="not an ONNX recovery export"):
        read_export(tmp_path / "junk")
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "recovery.json").write_text((out / "recovery.json").read_text())
    with pytest.raises(ValueError, match="condition.onnx is missing"):
        load_onnx_recovery(copy)
    (copy / "recovery.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="expected 'mdrc_rl.onnx_recovery'"):
        read_export(copy)


def test_mdrc_export_writes_the_folder_and_refuses_an_unknown_format(tmp_path, capsys):
    from mdrc_rl.cli import main

    assert main(["export", "--model", "jinan_2", "--format", "tflite", f"out={tmp_path / 'x'}"]) == 2
    assert "format must be one of ['onnx']" in capsys.readouterr().err and not (tmp_path / "x").exists()
    assert main(["export", "--model", "jinan_2", f"out={tmp_path / 'j2'}"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["folder"] == str(tmp_path / "j2") and printed["max_abs_difference"] <= TOLERANCE


@pytest.mark.sumo
def test_a_defense_takes_the_export_as_its_model_and_runs_the_closed_loop_torch_runs(exported):
    """``defense.model=<export folder>``: the default defense with its denoiser in onnxruntime; a grid2x2 episode
    under Gaussian noise gives the torch model's ATT (measured equal to the bit here; the noise the backends predict
    differs by ~1e-6, which a chaotic simulation could amplify on a longer run), and the record is keyed by the
    export's own content, never the torch checkpoint's."""
    from mdrc_rl.runs.episode import run_episode
    from mdrc_rl.runs.grid import defense_identity

    out, _ = exported
    runs = {model: run_episode("grid2x2", "advanced_max_pressure", 0, attack="gaussian:scale=3.5",
                               defense=f"mdrc:model={model}", progress=False, episode_seconds=300)
            for model in ("jinan_2", str(out))}  # fmt: skip
    assert runs[str(out)]["att"] == runs["jinan_2"]["att"] and runs[str(out)]["denoised_share"] > 0
    assert defense_identity(f"mdrc:model={out}")["checkpoint_sha256"] != defense_identity("mdrc:model=jinan_2")["checkpoint_sha256"]
    with pytest.raises(ValueError, match="is an ONNX export already"):
        export_onnx(out, out.parent / "again")
