"""Fuzz (issue 24): hostile bytes, files and overrides thrown at the loaders and the CLI.

Every input is either accepted or refused with a ``ValueError`` / ``TypeError`` (exit 2 from
the CLI) that says something; nothing else escapes, nothing hangs, a refused read leaves the
files it read as they were. Bounded: Hypothesis runs derandomized (the same examples on every
run, so CI is reproducible) with a fixed number of examples per target, each under a time limit.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import signal
import tempfile
from pathlib import Path

import hypothesis
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

ERRORS = (ValueError, TypeError)
FUZZ = settings(max_examples=20, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])  # fmt: skip


@contextlib.contextmanager
def time_limit(seconds: int):
    """Fail (TimeoutError) when the block runs longer than ``seconds``: a hang is a finding."""

    def expire(signum, frame):
        raise TimeoutError(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def accepted_or_refused(call, seconds: int = 20) -> str:
    """``call()`` under a time limit: 'accepted', or 'refused' with a non-empty message."""
    try:
        with time_limit(seconds):
            call()
    except ERRORS as err:
        assert str(err).strip(), f"{type(err).__name__} without a message"
        return "refused"
    return "accepted"


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------ checkpoints
@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory) -> bytes:
    import torch

    from mdrc_rl.diffusion import ConditionalDenoiser
    from mdrc_rl.diffusion.recovery import DiffusionRecovery
    from mdrc_rl.transforms import save_recovery

    torch.manual_seed(0)
    model = DiffusionRecovery(ConditionalDenoiser(n_features=2, embed_dim=8, hidden_dim=16, attention_dim=8, heads=2), ("pressure", "running"))
    return save_recovery(model, tmp_path_factory.mktemp("ckpt") / "m.pt").read_bytes()


def _mutated(data: bytes, draw) -> bytes:
    kind = draw(st.sampled_from(["random", "flip", "truncate", "append"]))
    if kind == "random":
        return draw(st.binary(max_size=2048))
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    if kind == "append":
        return data + draw(st.binary(min_size=1, max_size=64))
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 8))):
        out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
    return bytes(out)


@FUZZ
@given(data=st.data())
def test_random_checkpoint_bytes_never_escape_as_anything_but_a_clear_refusal(checkpoint_bytes, tmp_path, data):
    from mdrc_rl.controllers.learned import load_controller
    from mdrc_rl.diffusion.checkpoint import load_recovery

    path = tmp_path / "hostile.pt"
    path.write_bytes(_mutated(checkpoint_bytes, data.draw))
    accepted_or_refused(lambda: load_recovery(path))
    assert accepted_or_refused(lambda: load_controller("advanced_mplight", path=path)) == "refused"


# ------------------------------------------------------------------ city buffers
@pytest.fixture(scope="module")
def buffer_folder(tmp_path_factory, grid2x2) -> tuple[Path, str]:
    from mdrc_rl.collectors.buffers import CityBuffer, dummy_episode, episode_settings

    root = tmp_path_factory.mktemp("buffers")
    buffer = CityBuffer.create(root, "grid2x2", env={"episode_seconds": 60})
    rows = dummy_episode(4, 4, 2)  # grid2x2: 4 intersections; 60 s: 4 decisions
    folder = buffer.add_episode(episode_settings("fixed_time", buffer.city, seed=0), rows)
    return buffer.path, folder.name


@FUZZ
@given(data=st.data())
def test_a_corrupted_buffer_is_refused_and_left_as_it_was(buffer_folder, tmp_path, data):
    from mdrc_rl.collectors import load_training_data
    from mdrc_rl.collectors.buffers import CityBuffer

    source, episode = buffer_folder
    copy = Path(tempfile.mkdtemp(dir=tmp_path)) / "buffer"  # one copy per example
    shutil.copytree(source, copy)
    files = sorted(p for p in copy.rglob("*") if p.is_file())
    target = data.draw(st.sampled_from(files))
    kind = data.draw(st.sampled_from(["bytes", "json", "delete", "shape"]))
    if kind == "delete":
        target.unlink()
    elif kind == "json" or (kind == "shape" and target.suffix != ".json"):
        target.write_text(json.dumps(data.draw(st.recursive(st.none() | st.integers() | st.floats() | st.text(max_size=8),
                                                            lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                                                            max_leaves=8))))  # fmt: skip
    elif kind == "shape":  # a meta.json claiming another (maybe huge) shape
        meta = json.loads(target.read_text() or "{}")
        text = json.dumps(meta)
        huge = data.draw(st.sampled_from([10**12, -1, 0, 7, 2**40]))
        target.write_text(text.replace("[", f"[{huge}, ", 1) if "[" in text else text)
    else:
        target.write_bytes(_mutated(target.read_bytes() or b"\0", data.draw))
    before = snapshot(copy)

    def read():
        buffer = CityBuffer.open(copy)
        for name in buffer.episodes():
            buffer.episode(name).to_tensordict()
        load_training_data(copy)

    hypothesis.event(accepted_or_refused(read))
    assert snapshot(copy) == before  # a read never writes


# ------------------------------------------------------------------ city files
HOSTILE_NUMBERS = ["1e9", "-5", "nan", "inf", "abc", "0", "1e308", "", "-1e9", "3600"]
#: Values a city may well hold, so the fuzz also reaches files that load.
PLAIN_NUMBERS = ["300", "5", "1", "0.1", "600"]


@pytest.fixture(scope="module")
def city_folder(tmp_path_factory, grid2x2) -> Path:
    folder = tmp_path_factory.mktemp("city")
    shutil.copy(grid2x2.net_file, folder / "city.net.xml")
    return folder


@FUZZ
@given(attribute=st.sampled_from(["vehsPerHour", "number", "period", "probability", "begin", "end"]),
       value=st.sampled_from(HOSTILE_NUMBERS + PLAIN_NUMBERS), other=st.sampled_from(HOSTILE_NUMBERS + PLAIN_NUMBERS),
       net_cut=st.one_of(st.just(None), st.just(None), st.integers(0, 4000)))  # fmt: skip
def test_hostile_demand_and_net_files_are_refused_quickly(city_folder, tmp_path, attribute, value, other, net_cut):
    from mdrc_rl.runs.grid import resolve_scenario
    from mdrc_rl.scenarios import load_scenario

    folder = Path(tempfile.mkdtemp(dir=tmp_path)) / "city"  # one folder per example
    shutil.copytree(city_folder, folder)
    if net_cut is not None:
        net = folder / "city.net.xml"
        net.write_bytes(net.read_bytes()[:net_cut])
    rate = ' period="5"' if attribute in ("begin", "end") else f' {attribute}="{value}"'
    span = f'begin="{value if attribute == "begin" else 0}" end="{value if attribute == "end" else other}"'
    (folder / "flows.rou.xml").write_text(f'<routes><flow id="f1" {span}{rate} from="road_0_1_0" to="road_2_1_0"/></routes>')
    (folder / "city.sumocfg").write_text(
        '<configuration><input><net-file value="city.net.xml"/><route-files value="flows.rou.xml"/></input>'
        '<time><begin value="0"/><end value="300"/></time></configuration>'
    )

    def load():
        resolve_scenario(str(folder / "city.sumocfg"))
        load_scenario(str(folder / "city.sumocfg"))

    hypothesis.event(accepted_or_refused(load, seconds=30))


# ------------------------------------------------------------------ command-line overrides
KEYS = ["defense.steps", "defense.eta", "defense.ensemble", "defense.resamples", "defense.start_step", "defense.repaint_steps",
        "defense.trust_radius", "defense.noise_std", "env.reward_scale", "env.time_to_teleport", "env.episode_seconds",
        "attack.scale", "attack.rate", "seed"]  # fmt: skip
VALUES = ["0", "-1", "nan", "inf", "-inf", "1e30", "abc", "ü", "null", "[1,2]", "1e-300", "1000000000000", "3.5", "''"]


@FUZZ
@given(attack=st.sampled_from(["none", "gaussian", "minq", "mask_50", "pgd", "nope"]),
       defense=st.sampled_from(["none", "mdrc", "robustlight", "kalman", "hold", "nope"]),
       overrides=st.lists(st.tuples(st.sampled_from(KEYS), st.sampled_from(VALUES), st.booleans()), max_size=3))  # fmt: skip
def test_random_overrides_exit_0_or_2_and_a_refusal_names_what_was_wrong(tmp_path, monkeypatch, capsys, attack, defense, overrides):
    from mdrc_rl.cli import main

    tmp_path = Path(tempfile.mkdtemp(dir=tmp_path))  # one folder per example
    monkeypatch.chdir(tmp_path)
    argv = ["simulate", "--scenario", "grid2x2", "--show-config", f"attack={attack}", f"defense={defense}",
            *[f"{'+' if plus else ''}{key}={value}" for key, value, plus in overrides]]  # fmt: skip
    with time_limit(30):
        code = main(argv)
    err = capsys.readouterr().err
    assert code in (0, 2), (argv, code, err)
    assert "Traceback" not in err
    if code == 2:
        assert err.startswith("mdrc: error:") and len(err) > 20, err
    assert not any(tmp_path.iterdir()), "--show-config wrote a file"


def test_the_fuzz_inputs_include_the_cases_the_issue_names():
    """The hostile values the issue lists are among those thrown (a guard against a drifting fuzz)."""
    assert {"1e9", "nan", "-5"} <= set(HOSTILE_NUMBERS) and {"0", "-1", "nan", "1e30"} <= set(VALUES)


# ------------------------------------------------------------------ names that become paths
@FUZZ
@given(name=st.one_of(st.text(max_size=40), st.sampled_from(["..", "../../evil", "a/b", "/abs", ".hidden", "x\0y", "ok_name", "é"])))
def test_a_run_name_either_stays_inside_its_folder_or_is_refused(tmp_path, name):
    from mdrc_rl.configs.training import RecoveryTrainConfig, ReptileConfig

    for config in (RecoveryTrainConfig, ReptileConfig):
        made: dict[str, Path] = {}

        def build(config=config, made=made):
            made["run_dir"] = config(name=name, out_dir=str(tmp_path)).run_dir

        if accepted_or_refused(build, seconds=5) == "accepted":
            run_dir = Path(made["run_dir"]).resolve()
            assert run_dir.parent == tmp_path.resolve(), (name, run_dir)
