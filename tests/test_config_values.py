"""Values out of range and groups every command takes: refused or accepted the same way, before any simulation.

Issue 24, items 8 (values accepted silently), 10 (commands that did not take the same groups)
and 12 (what ``over_capacity`` flags, as docs/sensing.md says). docs/reliability/config_values.md
lists each hostile input with its test.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from mdrc_rl.cli import load_command_config, main
from mdrc_rl.configs import option_from_spec, resolve_option
from mdrc_rl.configs.checks import check_command

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def nothing_runs(monkeypatch):
    """Any episode, collection or training started fails the test: the refusal must come first."""
    import mdrc_rl.collectors
    import mdrc_rl.trainers.controller_run
    import mdrc_rl.trainers.meta_run
    import mdrc_rl.trainers.recovery_run
    from mdrc_rl.runs import grid

    def ran(*args, **kwargs):
        pytest.fail("a simulation or training started before its config was checked")

    monkeypatch.setattr(grid, "run_config", ran)
    monkeypatch.setattr(mdrc_rl.collectors, "collect", ran)
    for module, name in ((mdrc_rl.trainers.meta_run, "meta_train"), (mdrc_rl.trainers.meta_run, "finetune"),
                         (mdrc_rl.trainers.controller_run, "ControllerTrainer"), (mdrc_rl.trainers.recovery_run, "training_data")):  # fmt: skip
        monkeypatch.setattr(module, name, ran)


def refused(argv, capsys) -> str:
    """The error of ``mdrc argv``: exit 2, one line naming the problem, no traceback."""
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, (argv, err)
    assert "Traceback" not in err and err.startswith("mdrc: error: "), err
    return err


# ------------------------------------------------------------------ item 8: values accepted silently
@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["simulate", "defense=mdrc", "defense.steps=0"], ["defense.steps", "got 0", "[1, 1000]"]),
        (["simulate", "defense=mdrc", "defense.steps=-1"], ["defense.steps", "got -1"]),
        (["simulate", "defense=mdrc", "defense.eta=nan"], ["defense.eta", "got nan", "[0, 1]"]),
        (["simulate", "defense=mdrc", "defense.start_step=100000"], ["defense.start_step", "got 100000", "model's T"]),
        (["simulate", "defense=mdrc", "defense.repaint_steps=0"], ["defense.repaint_steps", "got 0"]),
        (["simulate", "defense=mdrc", "defense.resamples=-1"], ["defense.resamples", "got -1"]),
        (["simulate", "defense=mdrc", "defense.ensemble=0"], ["defense.ensemble", "got 0"]),
        (["simulate", "env.reward_scale=nan"], ["env.reward_scale", "got nan", "> 0"]),
        (["simulate", "env.time_to_teleport=-10"], ["env.time_to_teleport", "got -10", "-1 (no teleports)"]),
        (["compare", "--seeds", "0", "0"], ["seeds lists 0 more than once"]),
        (["compare", "--controllers", "fixed_time", "max_pressure", "fixed_time"], ["controllers lists fixed_time more than once"]),
        (["collect", "--attack", "gaussian:scale=1e30"], ["attack.scale", "got 1e+30", "[0, 1e+06]"]),
        (["meta-train", "--sources", "jinan_1"], ["sources must list two or more", "['jinan_1']"]),
    ],
)
def test_values_out_of_range_are_refused_before_anything_runs(argv, named, nothing_runs, capsys):
    err = refused(argv, capsys)
    for text in named:
        assert text in err, (argv, err)


@pytest.mark.parametrize(
    ("group", "option", "key", "value"),
    [
        ("defense", "mdrc", "steps", 0),
        ("defense", "mdrc", "ensemble", 0),
        ("defense", "robustlight", "repeats", 0),
        ("attack", "gaussian", "scale", 1e30),
        ("attack", "mad", "queries", 0),
        ("attack", "kriging", "rate", 1.5),
        ("defense", "mdrc", "mode", "fast"),
        ("attack", "pgd", "loss", "l2"),
    ],
)
def test_every_command_refuses_a_value_the_same_way(group, option, key, value, nothing_runs, capsys):
    """simulate, compare, a report grid's spec and the library (resolve_option): one message."""
    with pytest.raises(ValueError) as from_spec:
        option_from_spec(group, f"{option}:{key}={value}")
    message = str(from_spec.value)
    assert f"{group}.{key}" in message
    with pytest.raises(ValueError) as from_library:
        resolve_option(group, {"name": option_from_spec(group, option)["name"], key: value})
    assert str(from_library.value) == message
    for command in ("simulate", "compare"):
        err = refused([command, f"{group}={option}", f"{group}.{key}={value}"], capsys)
        assert message in err, (command, err)


@pytest.mark.parametrize(
    ("overrides", "named"),
    [
        (["defense=mdrc", "defense.mode=fast"], ["defense.mode", "'fast'", "('auto', 'denoise', 'inpaint', 'both')"]),
        (["defense=mdrc", "defense.when=sometimes"], ["defense.when", "'sometimes'", "('always', 'flagged')"]),
        (["defense=mdrc", "defense.bound=none"], ["defense.bound", "'none'", "('training', 'observation')"]),
        (["defense=mdrc", "defense.sampler=dpm"], ["defense.sampler", "'dpm'", "('ddim', 'ddpm')"]),
        (["defense=mdrc", "defense.warm_start=cold"], ["defense.warm_start", "'cold'", "('received', 'empty')"]),
        (["defense=mdrc", "defense.inconsistent=kept"], ["defense.inconsistent", "'kept'", "('boxed', 'dropped')"]),
        (["defense=mdrc", "defense.sanity=maybe"], ["defense.sanity", "'maybe'", "['negative', 'over_capacity', 'absurd']"]),
        (["defense=last_value", "defense.sanity=[negative,loud]"], ["defense.sanity", "loud", "['negative', 'over_capacity', 'absurd']"]),
        (["env.reward=speed"], ["env.reward", "'speed'", "('queue', 'pressure')"]),
        (["env.features=[pressure,speed]"], ["env.features", "'speed'", "raw_pressure"]),
        (["attack=mad", "attack.method=guess"], ["attack.method", "'guess'", "('query', 'pgd')"]),
        (["attack=minq", "attack.objective=scores"], ["attack.objective", "'scores'", "('auto', 'q_values', 'action')"]),
        (["attack=pgd", "attack.loss=l2"], ["attack.loss", "'l2'", "('margin', 'ce', 'minq')"]),
        (["attack=kriging", "attack.resample=hourly"], ["attack.resample", "'hourly'", "('episode', 'step')"]),
        (["attack=phase_aware", "attack.pattern=flip"], ["attack.pattern", "'flip'", "('hold', 'avoid')"]),
        (["attack=history_poison", "attack.method=guess"], ["attack.method", "'guess'", "('drift', 'lookahead')"]),
        (["attack=mask_25", "attack.directions=[W,X]"], ["attack.directions", "'X'", "('W', 'E', 'N', 'S')"]),
    ],
)
def test_choice_fields_are_refused_with_the_accepted_values_before_anything_runs(overrides, named, nothing_runs, capsys):
    """A choice field was checked only when its transform was built, after the run started."""
    for command in ("simulate", "compare", "collect"):
        if command == "collect" and overrides[0].startswith("defense"):
            continue  # collect has no defense
        err = refused([command, *overrides, "--quiet"], capsys)
        for text in named:
            assert text in err, (command, err)


def test_a_valid_config_resolves_to_what_it_did():
    """The checks only refuse: the store keys are hashes of these resolved dicts."""
    assert resolve_option("defense", {"name": "mdrc", "steps": 8})["steps"] == 8
    assert option_from_spec("defense", "mdrc:eta=1.0,trust_radius=4.0")["eta"] == 1.0
    assert resolve_option("attack", {"name": "gaussian"}) == {"name": "gaussian", "scale": 3.5}
    cfg = load_command_config("simulate", ["env.time_to_teleport=-1", "defense=mdrc", "defense.start_step=100"])
    assert check_command("simulate", cfg) is cfg


def test_a_start_step_beyond_the_models_T_is_refused_when_the_defense_is_built():
    """The config bounds start_step by the largest T (1000); the model's own T is checked at load, before the episode."""
    from mdrc_rl.transforms.defense_factory import make_defense

    with pytest.raises(ValueError, match=r"defense\.start_step=150 is beyond the model's T=100"):
        make_defense({"name": "mdrc", "start_step": 150}, ("pressure", "running"))
    assert make_defense({"name": "mdrc", "start_step": 100}, ("pressure", "running")) is not None


# ------------------------------------------------------------------ item 10: the same groups everywhere
def test_compare_takes_controller_specs_and_the_controller_group():
    from mdrc_rl.configs.checks import controller_specs

    cfg = load_command_config("compare", ["controllers=[advanced_mplight,fixed_time]", "controller=advanced_mplight",
                                          "controller.transfer_from=hangzhou_1"])  # fmt: skip
    assert [(c["name"], c["transfer_from"]) for c in controller_specs(cfg)] == [("advanced_mplight", "hangzhou_1"), ("fixed_time", None)]
    cfg = load_command_config("compare", ["controllers=['advanced_mplight:transfer_from=jinan_1']"])
    assert controller_specs(cfg) == [{"name": "advanced_mplight", "checkpoint": None, "transfer_from": "jinan_1"}]


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["compare", "--controllers", "fixed_time", "advanced_mplight:transfer_from=atlantis"], "atlantis"),
        (["compare", "--controllers", "fixed_time", "advanced_mplight:checkpoint=/nowhere/q.pt"], "/nowhere/q.pt"),
        (["compare", "--controllers", "fixed_time", "advanced_mplight:transfer=jinan_1"], "transfer"),
        (["compare", "controller.transfer_from=jinan_1"], "applies only to learned controllers"),
        (["compare", "defense=robustlight"], "trained on the target city only"),
        (["compare", "defense=mdrc", "defense.start_step=151"], "beyond the model's T=150"),  # the default's model: jinan_2_T150
        (["compare", "controller=advanced_mplight", "controller.transfer_from=jinan_1"], "lists no advanced_mplight"),
        (["collect", "--scenarios", "grid2x2", "scenario.unmappable=skip"], "not both"),
        (["collect", "--scenarios", "grid2x2:unmappable=sometimes"], "unmappable"),
        (["collect", "attack=gaussian", "attack.scale=1e30"], "attack.scale must be a finite number in [0, 1e+06]"),
        (["collect", "--attack", "mad", "attack=gaussian"], "not both"),
        (["train-controller", "env.features=[queue]"], "advanced_mplight trains on features ('pressure', 'running')"),
        (["train-controller", "env.reward=pressure", "controller=advanced_colight"], "advanced_colight trains on features ('pressure', 'running') with reward 'queue'"),
        (["train-controller", "episode_seconds=60", "env.episode_seconds=120"], "not both"),
        (["train-recovery", "scenario.unmappable=sometimes"], "scenario.unmappable must be one of"),
        (["finetune", "env.time_to_teleport=-10"], "env.time_to_teleport must be a finite number"),
        (["meta-train", "--sources", "grid2x2:unmappable=sometimes", "jinan_1"], "scenario.unmappable must be one of"),
        (["meta-train", "--sources", "grid2x2:colour=red", "jinan_1"], "'grid2x2:colour=red'"),
        (["meta-train", "--sources", "grid2x2", "atlantis:unmappable=skip"], "'atlantis:unmappable=skip'"),
        (["meta-train", "--sources", "grid2x2", "jinan_1", "held_out='jinan_2:unmappable=maybe'"], "scenario.unmappable"),
        (["train-recovery", "data=/nowhere/grid2x2", "env.yellow=3"], "env.yellow has no effect with data=/nowhere/grid2x2"),
        (["finetune", "data=/nowhere/grid2x2", "scenario.unmappable=skip"], "scenario.unmappable has no effect with data="),
        (["train-controller", "env.reward=queue"], "advanced_mplight trains on features ('pressure', 'running') with reward 'pressure'"),
    ],
)
def test_bad_groups_are_refused_before_the_first_episode(argv, named, nothing_runs, capsys):
    assert named in refused([*argv, "--scenario", "grid2x2"] if argv[0] == "compare" else [*argv, "--quiet"], capsys)


@pytest.mark.sumo
def test_compare_runs_a_controller_zero_shot(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["compare", "--scenario", "grid2x2", "--controllers", "advanced_mplight:transfer_from=jinan_1", "fixed_time",
                 "env.episode_seconds=30", "--quiet", "--out", str(out)]) == 0  # fmt: skip
    assert [row.split()[1] for row in capsys.readouterr().out.splitlines()[1:3]] == ["advanced_mplight", "fixed_time"]


@pytest.fixture
def collected(monkeypatch):
    """The cities ``mdrc collect`` hands to the collector (nothing runs)."""
    import mdrc_rl.collectors

    got = []
    monkeypatch.setattr(mdrc_rl.collectors, "collect", lambda cities, *a, **k: got.extend(cities) or {})
    return got


def test_collect_takes_the_scenario_group(collected, tmp_path, monkeypatch):
    root = f"root={tmp_path / 'buffers'}"
    assert main(["collect", "--scenario", "grid2x2", "scenario.unmappable=skip", root, "--quiet"]) == 0
    assert [(c["name"], c["unmappable"]) for c in collected] == [("grid2x2", "skip")]
    collected.clear()
    assert main(["collect", "--scenarios", "grid2x2:unmappable=skip", "jinan_1", root, "--quiet"]) == 0
    assert [(c["name"], c["unmappable"]) for c in collected] == [("grid2x2", "skip"), ("jinan_1", "error")]


def test_collect_takes_the_attack_group(tmp_path, monkeypatch):
    """``attack=gaussian attack.scale=2.0`` as ``mdrc simulate`` takes it; the spec spelling gives the same attack."""
    import mdrc_rl.collectors

    attacks = []
    monkeypatch.setattr(mdrc_rl.collectors, "collect", lambda cities, *a, **k: attacks.append(k["attack"]) or {})
    run = ["collect", "--scenario", "grid2x2", f"root={tmp_path / 'buffers'}", "--quiet"]
    for given in (["attack=gaussian", "attack.scale=2.0"], ["--attack", "gaussian:scale=2.0"], ["--attack-spec", "gaussian:scale=2.0"],
                  ["attack=mask_50", "+attack.detector.recall=0.5"], []):  # fmt: skip
        assert main([*run, *given]) == 0, given
    mask = {"name": "sensor_failure", "directions": ["W", "E"], "detector": {"recall": 0.5, "precision": 1.0}}
    assert attacks == [{"name": "gaussian", "scale": 2.0}] * 3 + [mask, None]


class EnvBuilt(Exception):
    """Raised in place of building a trainer's env: what it was given is recorded, nothing simulates."""


@pytest.mark.parametrize(
    "argv",
    [
        ["train-controller", "logger=none", "out_dir={tmp}/controllers"],
        ["train-recovery", "logger=none", "store={tmp}/store", "out_dir={tmp}/recovery"],
        ["finetune", "store={tmp}/store", "buffers={tmp}/buffers", "out_dir={tmp}/finetune"],
    ],
)
def test_the_trainers_build_their_env_from_the_scenario_and_env_groups(argv, tmp_path, monkeypatch):
    """``scenario.unmappable=skip`` and the env group reach the env a trainer builds (they were dropped or refused)."""
    import mdrc_rl.envs
    from mdrc_rl.trainers import controller_dqn

    built = []

    def env(*args, **kwargs):
        built.append(kwargs)
        raise EnvBuilt

    monkeypatch.setattr(controller_dqn, "TrafficSignalEnv", env)
    monkeypatch.setattr(mdrc_rl.envs, "TrafficSignalEnv", env)  # the collector's, for a recording
    with pytest.raises(EnvBuilt):
        main([*(a.format(tmp=tmp_path) for a in argv), "--scenario", "grid2x2", "scenario.unmappable=skip",
              "env.time_to_teleport=-1", "env.yellow=3", "--quiet"])  # fmt: skip
    assert len(built) == 1
    assert (built[0]["unmappable"], built[0]["time_to_teleport"], built[0]["yellow"]) == ("skip", -1, 3), built[0]


class Recorded(Exception):
    """Raised in place of meta-training: the recordings asked for are kept, nothing simulates."""


def test_meta_train_records_its_named_sources_with_their_scenario_specs(tmp_path, monkeypatch):
    """``--sources grid2x2:unmappable=skip`` as ``mdrc collect --scenarios`` reads it; the setting reaches the recording."""
    import mdrc_rl.collectors.recordings
    from mdrc_rl.trainers import meta_run

    recorded = []

    def trainer(config):
        raise Recorded

    monkeypatch.setattr(mdrc_rl.collectors.recordings, "recording", lambda store, config, **k: recorded.append(config) or tmp_path)
    monkeypatch.setitem(meta_run.META_TRAINERS, "reptile", trainer)
    (tmp_path / "scenario").mkdir()
    (tmp_path / "scenario" / "my_city.yaml").write_text("name: jinan_1\nunmappable: skip\n")
    monkeypatch.setenv("MDRC_CONFIG_PATH", str(tmp_path))
    with pytest.raises(Recorded):
        main(["meta-train", "--sources", "grid2x2:unmappable=skip", "my_city", "hangzhou_1", f"buffers={tmp_path / 'b'}",
              f"store={tmp_path / 's'}", f"out_dir={tmp_path / 'm'}", "logger=none", "--quiet"])  # fmt: skip
    scenarios = [c["scenario"] for c in recorded]
    assert [(s["name"], s.get("unmappable")) for s in scenarios] == [("grid2x2", "skip"), ("jinan_1", "skip"), ("hangzhou_1", None)]
    from mdrc_rl.collectors.recordings import recording_config

    assert recorded[2] == recording_config("hangzhou_1", "advanced_max_pressure", [0])  # a plain name keeps its store key


def test_a_source_spec_its_buffer_was_not_collected_with_is_refused(tmp_path, nothing_runs, capsys):
    """A named source with a buffer is read from it: a setting its spec gives must be the buffer's."""
    from mdrc_rl.collectors.buffers import CityBuffer
    from mdrc_rl.trainers.given import check_given

    CityBuffer.create(tmp_path / "buffers", "grid2x2").close()
    buffers = f"buffers={tmp_path / 'buffers'}"
    err = refused(["meta-train", "--sources", "grid2x2:unmappable=skip", "jinan_1", buffers, "--quiet"], capsys)
    assert f"is read from its buffer {tmp_path / 'buffers' / 'grid2x2'}, collected with unmappable='error'" in err, err
    for sources in (["grid2x2", "jinan_1"], ["grid2x2:unmappable=error", "jinan_1:unmappable=skip"]):
        overrides = [f"sources={sources}", buffers]
        check_given("meta_train", load_command_config("meta-train", overrides), overrides)


def test_settings_the_data_make_unused_are_refused_only_when_changed(tmp_path, nothing_runs, capsys):
    """With data= or a city buffer no env is built: a changed env.* or scenario.* is refused; a default or the data's own is not."""
    from mdrc_rl.collectors.buffers import CityBuffer
    from mdrc_rl.trainers.given import check_given

    CityBuffer.create(tmp_path / "buffers", "grid2x2", env={"yellow": 3}).close()
    buffers = f"buffers={tmp_path / 'buffers'}"
    err = refused(["finetune", "--scenario", "grid2x2", buffers, "env.decision_interval=20", "--quiet"], capsys)
    assert f"env.decision_interval has no effect with the city's buffer {tmp_path / 'buffers' / 'grid2x2'}" in err, err
    assert "recorded with env.decision_interval=15" in err, err
    for given in (["env.yellow=3"], ["env.decision_interval=15"], []):  # the buffer's own, a default: nothing unused
        overrides = ["scenario=grid2x2", buffers, *given]
        check_given("finetune", load_command_config("finetune", overrides), overrides)
    overrides = ["scenario=grid2x2", "data=/nowhere/grid2x2", "env.yellow=5"]
    check_given("train_recovery", load_command_config("train-recovery", overrides), overrides)


def test_train_controller_refuses_a_reward_given_that_is_not_the_controllers(nothing_runs, capsys):
    """``env.reward=queue`` is the default: given on the command line, it is told from not given."""
    from mdrc_rl.trainers.given import check_given

    err = refused(["train-controller", "controller=advanced_mplight", "env.reward=queue", "--quiet"], capsys)
    assert "got ['pressure', 'running'] and 'queue'" in err, err
    for overrides in (["controller=advanced_colight", "env.reward=queue"], ["controller=advanced_mplight", "env.reward=pressure"], []):
        check_given("train_controller", load_command_config("train-controller", overrides), overrides)


def test_collect_takes_a_scenario_yaml_from_the_config_path(collected, tmp_path, monkeypatch):
    (tmp_path / "scenario").mkdir()
    (tmp_path / "scenario" / "my_city.yaml").write_text("name: grid2x2\nunmappable: skip\n")
    monkeypatch.setenv("MDRC_CONFIG_PATH", str(tmp_path))
    root = f"root={tmp_path / 'buffers'}"
    for argv in (["--scenario", "my_city"], ["--scenarios", "my_city"]):
        collected.clear()
        assert main(["collect", *argv, root, "--quiet"]) == 0, argv
        assert [(c["name"], c["unmappable"]) for c in collected] == [("grid2x2", "skip")], argv


# ------------------------------------------------------------------ item 12: what over_capacity flags
def test_over_capacity_leaves_a_negative_count_to_the_negative_check_as_the_docs_say():
    import torch

    from mdrc_rl.testing import MockSignalEnv
    from mdrc_rl.transforms import SensorSanityCheck

    td = MockSignalEnv(n_agents=1).reset()
    td["agents", "observation"][0, 3] = torch.tensor([0.0, -2.0])  # a negative running count
    td["agents", "observation"][0, 5] = torch.tensor([-9.0, 0.0])  # pressure below -outgoing
    bounds = (torch.tensor([-5.0, 0.0]), torch.tensor([5.0, 5.0]))
    both = SensorSanityCheck(("pressure", "running"), bounds=bounds).flags(td)
    assert both["negative"][0, 3, 1] and not both["over_capacity"][0, 3, 1]  # counted once, as negative
    assert both["over_capacity"][0, 5, 0] and not both["negative"][0, 5, 0]  # pressure is not a count
    alone = SensorSanityCheck(("pressure", "running"), bounds=bounds, checks=("over_capacity",)).flags(td)
    assert alone["over_capacity"][0, 3, 1]  # without the negative check, below 0 is outside the range
    row = next(line for line in (REPO / "docs" / "sensing.md").read_text().splitlines() if line.startswith("| `over_capacity`"))
    assert "below 0 included" not in row and "counted as `negative`" in row, row
