"""Loading recovery and controller checkpoints: bad files are clear ValueErrors, and the
shipped MDRC model recovers a recorded jinan_1 window."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import torch

from mdrc_rl.controllers import learned
from mdrc_rl.controllers.learned import load_controller, read_checkpoint, shipped_checkpoint
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion import checkpoint as recovery_checkpoint
from mdrc_rl.diffusion.checkpoint import load_recovery, recovery_dict, shipped_recovery
from mdrc_rl.diffusion.recovery import DiffusionRecovery

DATA = Path(__file__).parent / "data"
SMALL = {"embed_dim": 16, "hidden_dim": 32, "attention_dim": 16, "heads": 2}
FEATURES = ("pressure", "running")
RECOVERY_EXPECTED = "expected an mdrc_rl recovery checkpoint written by `mdrc train-recovery`"
CONTROLLER_EXPECTED = "expected an mdrc_rl controller checkpoint written by `mdrc train-controller`"


def recovery_data() -> dict:
    torch.manual_seed(0)
    return recovery_dict(DiffusionRecovery(ConditionalDenoiser(n_features=2, **SMALL), FEATURES, scale=3.0))


def write(data: dict, path: Path) -> Path:
    torch.save(data, path)
    return path


def controller_data(controller: str) -> dict:
    """A shipped controller checkpoint as a dict (no SUMO needed to read one)."""
    scenario = "jinan_1" if controller == "advanced_mplight" else "cologne8"
    return torch.load(shipped_checkpoint(controller, scenario), weights_only=True)


# ------------------------------------------------------------------ unreadable files
def bad_files(tmp_path: Path, good: Path) -> dict[str, Path]:
    """An empty file, the first half of a good checkpoint and 1 KiB of random bytes."""
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    truncated = tmp_path / "truncated.pt"
    blob = good.read_bytes()
    truncated.write_bytes(blob[: len(blob) // 2])
    noise = tmp_path / "noise.pt"
    g = torch.Generator().manual_seed(0)
    noise.write_bytes(b"\x00" + bytes(torch.randint(0, 256, (1023,), generator=g, dtype=torch.uint8).tolist()))
    return {"empty": empty, "truncated": truncated, "noise": noise}


WHY = {
    "empty": r"is empty \(0 bytes\)",
    "truncated": r"is truncated",
    "noise": r"is not a torch checkpoint",
}


@pytest.mark.parametrize("kind", sorted(WHY))
def test_unreadable_recovery_file_says_what_is_wrong_and_what_was_expected(tmp_path, kind):
    path = bad_files(tmp_path, write(recovery_data(), tmp_path / "good.pt"))[kind]
    with pytest.raises(ValueError) as err:
        load_recovery(path)
    message = str(err.value)
    assert message.startswith(str(path)), message
    assert re.search(WHY[kind], message), message
    assert "not a loadable recovery checkpoint" in message and RECOVERY_EXPECTED in message
    assert "central directory" not in message and "Weights only load failed" not in message


@pytest.mark.parametrize("kind", sorted(WHY))
def test_unreadable_controller_file_says_what_is_wrong_and_what_was_expected(tmp_path, kind):
    path = bad_files(tmp_path, write(controller_data("advanced_mplight"), tmp_path / "good.pt"))[kind]
    with pytest.raises(ValueError) as err:
        read_checkpoint(path)
    message = str(err.value)
    assert message.startswith(str(path)), message
    assert re.search(WHY[kind], message), message
    assert "not a loadable controller checkpoint" in message and CONTROLLER_EXPECTED in message


def test_pickled_objects_are_named(tmp_path):
    path = write({"format": "mdrc_rl.recovery", "obj": torch.nn.Identity()}, tmp_path / "obj.pt")
    with pytest.raises(ValueError, match=r"pickles the Python object torch\.nn\.modules\.linear\.Identity"):
        load_recovery(path)


# ------------------------------------------------------------------ recovery checkpoints
def test_recovery_wrong_shape_names_file_parameter_and_shapes(tmp_path):
    data = recovery_data()
    want = tuple(data["state_dict"]["denoiser.head.0.weight"].shape)
    data["state_dict"]["denoiser.head.0.weight"] = torch.zeros(3, 5)
    path = write(data, tmp_path / "shape.pt")
    with pytest.raises(ValueError) as err:
        load_recovery(path)
    message = str(err.value)
    assert str(path) in message and "'denoiser.head.0.weight'" in message
    assert "shape (3, 5)" in message and f"expects {want}" in message


@pytest.mark.parametrize(
    ("name", "value"),
    [("denoiser.lag", float("nan")), ("denoiser.head.4.bias", float("inf")), ("scale", float("-inf")),
     ("feature_mean", float("nan")), ("sample_clip", float("nan"))],
)  # fmt: skip
def test_recovery_non_finite_weights_are_refused(tmp_path, name, value):
    data = recovery_data()
    data["state_dict"][name] = data["state_dict"][name].clone().fill_(value)
    path = write(data, tmp_path / "nan.pt")
    with pytest.raises(ValueError, match=rf"{path}: parameter '{name}' holds \d+ NaN"):
        load_recovery(path)


def test_recovery_unbounded_sample_clip_is_allowed(tmp_path):
    data = recovery_data()
    assert data["state_dict"]["sample_clip"] == float("inf")
    assert load_recovery(write(data, tmp_path / "ok.pt"), features=FEATURES)._clip() is None


@pytest.mark.parametrize(
    ("section", "field", "value", "allowed"),
    [
        ("denoiser", "hidden_dim", 999_999_999, r"\[1, 4096\]"),
        ("denoiser", "embed_dim", 0, r"\[2, 4096\]"),
        ("denoiser", "attention_dim", 10**6, r"\[1, 4096\]"),
        ("denoiser", "heads", -1, r"\[1, 64\]"),
        ("denoiser", "history", True, r"\[1, 256\]"),
        ("denoiser", "n_phases", 8.0, r"\[1, 64\]"),
        ("denoiser", "n_features", "2", r"\[1, 64\]"),
        (None, "diffusion_steps", 10**7, r"\[1, 1000\]"),
        (None, "diffusion_steps", 100.0, r"\[1, 1000\]"),
    ],
)
def test_recovery_size_fields_are_checked_before_building(tmp_path, monkeypatch, section, field, value, allowed):
    data = recovery_data()
    (data[section] if section else data)[field] = value
    path = write(data, tmp_path / "big.pt")

    def never(**kwargs):
        pytest.fail(f"the denoiser was built from unchecked settings {kwargs}")

    monkeypatch.setattr(recovery_checkpoint, "ConditionalDenoiser", never)
    with pytest.raises(ValueError) as err:
        load_recovery(path)
    message = str(err.value)
    assert str(path) in message and f"{field}={value!r}" in message, message
    assert re.search(allowed, message), message


def test_recovery_denoiser_settings_with_unknown_or_missing_keys(tmp_path):
    data = recovery_data()
    data["denoiser"]["dropout"] = 0.1
    del data["denoiser"]["heads"]
    with pytest.raises(ValueError, match=r"missing keys \['heads'\] and unknown keys \['dropout'\]"):
        load_recovery(write(data, tmp_path / "keys.pt"))


def test_recovery_state_dict_with_unknown_or_missing_keys_lists_them(tmp_path):
    data = recovery_data()
    del data["state_dict"]["denoiser.lag"], data["state_dict"]["scale"]
    data["state_dict"]["denoiser.extra.weight"] = torch.zeros(2)
    path = write(data, tmp_path / "keys.pt")
    with pytest.raises(ValueError) as err:
        load_recovery(path)
    message = str(err.value)
    missing, unknown = re.search(r"missing keys (\[.*\]), unknown keys (\[.*\])", message).groups()
    assert str(path) in message
    assert sorted(ast.literal_eval(missing)) == ["denoiser.lag", "scale"]
    assert ast.literal_eval(unknown) == ["denoiser.extra.weight"]


# ------------------------------------------------------------------ controller checkpoints
@pytest.mark.parametrize("controller", ["advanced_mplight", "advanced_colight"])
def test_shipped_controller_checkpoints_pass_the_checks(tmp_path, controller):
    policy = load_controller(controller, path=write(controller_data(controller), tmp_path / "c.pt"))
    assert policy is not None


def test_controller_wrong_shape_names_file_parameter_and_shapes(tmp_path):
    data = controller_data("advanced_mplight")
    name = next(k for k, v in data["state_dict"].items() if v.dim() == 2 and v.is_floating_point())
    want = tuple(data["state_dict"][name].shape)
    data["state_dict"][name] = torch.zeros(want[0] + 1, want[1])
    path = write(data, tmp_path / "shape.pt")
    with pytest.raises(ValueError) as err:
        load_controller("advanced_mplight", path=path)
    message = str(err.value)
    assert str(path) in message and repr(name) in message
    assert str((want[0] + 1, want[1])) in message and str(want) in message


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_controller_non_finite_weights_are_refused(tmp_path, value):
    data = controller_data("advanced_colight")
    name = next(k for k, v in data["state_dict"].items() if v.is_floating_point())
    data["state_dict"][name] = data["state_dict"][name].clone()
    data["state_dict"][name].view(-1)[0] = value
    path = write(data, tmp_path / "nan.pt")
    with pytest.raises(ValueError, match=rf"{path}: parameter '{name}' holds 1 NaN or infinite"):
        load_controller("advanced_colight", path=path)


def test_controller_state_dict_with_unknown_or_missing_keys_lists_them(tmp_path):
    data = controller_data("advanced_mplight")
    first = next(iter(data["state_dict"]))
    del data["state_dict"][first]
    data["state_dict"]["bonus.weight"] = torch.zeros(1)
    with pytest.raises(ValueError, match=rf"missing keys \['{first}'\], unknown keys \['bonus.weight'\]"):
        load_controller("advanced_mplight", path=write(data, tmp_path / "keys.pt"))


def _set(data: dict, where: str, value) -> None:
    *parents, leaf = where.split(".")
    target = data
    for key in parents:
        target = target[key]
    target[leaf] = value


@pytest.mark.parametrize(
    ("controller", "where", "value", "expected"),
    [
        ("advanced_mplight", "model_kwargs.hidden_dim", 999_999_999, r"hidden_dim=999999999 is out of range: expected an int in \[1, 4096\]"),
        ("advanced_mplight", "model_kwargs.embed_dim", 16.0, r"embed_dim=16.0 is a float: expected an int in \[1, 4096\]"),
        ("advanced_mplight", "model_kwargs.depth", 3, r"unknown keys \['depth'\]"),
        ("advanced_mplight", "model_kwargs.obs_scale", float("nan"), r"obs_scale=nan: expected a positive finite float"),
        ("advanced_colight", "model_kwargs.n_heads", 10**5, r"n_heads=100000 is out of range: expected an int in \[1, 64\]"),
        ("advanced_colight", "model_kwargs.head_dim", True, r"head_dim=True is a bool"),
        ("advanced_colight", "n_agents", 10**9, r"n_agents=1000000000 is out of range: expected an int in \[1, 4096\]"),
        ("advanced_mplight", "n_agents", 0, r"n_agents=0 is out of range"),
        ("advanced_mplight", "layout.phase_names", ["WT_ET"] * 9, r"phase_names=.* expected a list of 1 to 8 names"),
        ("advanced_mplight", "layout.phase_names", ["WT_ET", "XX_YY"], r"phase_names holds 'XX_YY', not a phase"),
        ("advanced_mplight", "layout.features", [], r"features=\[\]: expected a list of 1 to 64 names"),
        ("advanced_colight", "neighbours", torch.full((8, 5), 99), r"neighbours holds indices outside \[0, 8\)"),
        ("advanced_colight", "neighbours", torch.zeros(8, 10**4, dtype=torch.long), r"neighbours has shape \(8, 10000\)"),
    ],
)  # fmt: skip
def test_controller_size_fields_are_checked_before_building(tmp_path, monkeypatch, controller, where, value, expected):
    data = controller_data(controller)
    _set(data, where, value)
    path = write(data, tmp_path / "big.pt")

    def never(*args, **kwargs):
        pytest.fail(f"the network was built from unchecked settings {kwargs}")

    monkeypatch.setattr(learned, "build_q_network", never)
    with pytest.raises(ValueError, match=rf"^{path}(: \w+)?.*{expected}"):
        load_controller(controller, path=path)


# ------------------------------------------------------------------ the shipped MDRC model
@pytest.fixture(scope="module")
def shipped_mdrc() -> DiffusionRecovery:
    return load_recovery(shipped_recovery("jinan_2"), features=FEATURES)


@pytest.fixture(scope="module")
def jinan1_window() -> dict:
    """40 clean decisions of jinan_1 (see tests/data/make_jinan1_window.py)."""
    window = torch.load(DATA / "jinan1_window.pt", weights_only=True)
    assert window["states"].shape == (40, 12, 12, 2) and window["features"] == list(FEATURES)
    return window


def recover_window(model: DiffusionRecovery, window: dict, received: torch.Tensor, trusted: torch.Tensor | None):
    """Recover a (T, N, 12, F) window decision by decision, as MDRCRecovery does: the
    history is the last H recovered states, warm-started with the first received one."""
    valid = window["valid"]
    g = torch.Generator().manual_seed(0)
    history, out = None, []
    for t in range(received.shape[0]):
        obs = received[t]
        if history is None:
            warm = obs if trusted is None else obs * trusted.unsqueeze(-1)
            history = warm.unsqueeze(1).expand(-1, model.history, -1, -1).clone()
        if trusted is None:
            rec = model.denoise(obs, history, window["phases"][t], valid, noise_std=3.5, generator=g)
        else:
            rec = model.inpaint(obs, trusted & valid, history, window["phases"][t], valid, generator=g)
        history = torch.cat([history[:, 1:], rec.unsqueeze(1)], dim=1)
        out.append(rec)
    return torch.stack(out)


def errors(x: torch.Tensor, clean: torch.Tensor, mask: torch.Tensor) -> tuple[float, float]:
    """MAE and RMSE over the channels in ``mask`` (both features)."""
    e = (x - clean)[mask]
    return float(e.abs().mean()), float(e.pow(2).mean().sqrt())


def test_shipped_mdrc_denoises_a_recorded_jinan_1_window(shipped_mdrc, jinan1_window):
    clean, valid = jinan1_window["states"], jinan1_window["valid"]
    g = torch.Generator().manual_seed(1234)
    corrupted = clean + 3.5 * torch.randn(clean.shape, generator=g) * valid.unsqueeze(-1)
    recovered = recover_window(shipped_mdrc, jinan1_window, corrupted, trusted=None)
    mask = valid.expand(clean.shape[:-1])
    mae_recovered, _ = errors(recovered, clean, mask)
    mae_corrupted, _ = errors(corrupted, clean, mask)
    # Measured: 0.945 vs 2.816 (ratio 0.34; 0.32 to 0.34 over sampler seeds 0-4). A model
    # with shuffled or re-initialised weights reaches a ratio of 0.79 to 0.82.
    assert mae_corrupted == pytest.approx(2.8, abs=0.1)
    assert mae_recovered < 0.5 * mae_corrupted, (mae_recovered, mae_corrupted)


def test_shipped_mdrc_inpaints_a_failed_west_approach(shipped_mdrc, jinan1_window):
    clean, valid = jinan1_window["states"], jinan1_window["valid"]
    trusted = torch.ones(valid.shape, dtype=torch.bool)
    trusted[:, 0:3] = False  # approach W (channels W_L, W_T, W_R) reports nothing
    received = clean * trusted.unsqueeze(-1)  # what the failed sensors deliver: zeros
    recovered = recover_window(shipped_mdrc, jinan1_window, received, trusted)
    assert torch.equal(recovered[..., 3:, :], clean[..., 3:, :]), "trusted channels must pass unchanged"
    masked = (valid & ~trusted).expand(clean.shape[:-1])
    mae_recovered, rmse_recovered = errors(recovered, clean, masked)
    mae_zero, rmse_zero = errors(received, clean, masked)
    # Measured: MAE 0.867 vs 0.969 (ratio 0.89), RMSE 1.364 vs 1.603 (0.85); 0.88-0.90 and
    # 0.83-0.85 over sampler seeds 0-4. Broken weights: MAE 6.5 to 12 (ratio >= 6.7).
    assert mae_recovered < 0.95 * mae_zero, (mae_recovered, mae_zero)
    assert rmse_recovered < 0.9 * rmse_zero, (rmse_recovered, rmse_zero)
