"""Fidelity that predicts control (``runs/fidelity.py``) and the ranking of metrics by ATT (``runs/metric_ranking.py``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from repo_scripts import load_script
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from mdrc_rl import keys
from mdrc_rl.controllers.rule_based import MaxPressure
from mdrc_rl.layout import PHASES_4, channel_index
from mdrc_rl.phases import phase_availability, phase_matrix
from mdrc_rl.runs.fidelity import (
    ControlFidelity,
    channel_bias,
    decision_agreement,
    phase_pressure_bias,
    phase_pressures,
    policy_decider,
    pressure_order_agreement,
    rule_based_deciders,
)
from mdrc_rl.runs.metric_ranking import (
    CellKey,
    episode_cells,
    kendall_tau,
    rank_against_att,
    replay_cells,
    spearman,
)
from mdrc_rl.runs.records import example_result, record_problems
from mdrc_rl.runs.store import ResultStore

ROOT = Path(__file__).resolve().parents[1]
MATRIX = phase_matrix(PHASES_4)
FEATURES = ("pressure", "running")
N = 3


def _states(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(clean (T, N, 12, 2) non-negative states, valid (N, 12) with intersection 0 lacking its west approach)."""
    gen = torch.Generator().manual_seed(seed)
    clean = torch.rand(5, N, 12, 2, generator=gen) * 6
    valid = torch.ones(N, 12, dtype=torch.bool)
    valid[0, :3] = False
    return clean * valid.unsqueeze(-1), valid


def _td(observation: torch.Tensor, valid: torch.Tensor, phase: int = 0) -> TensorDict:
    agents = {"observation": observation, "valid": valid, "phase": torch.eye(8)[[phase] * valid.shape[0]]}
    return TensorDict({keys.AGENTS: TensorDict(agents, batch_size=(valid.shape[0],))}, batch_size=())


def test_a_known_offset_is_the_channel_bias_and_reaches_the_phases_that_serve_it():
    clean, valid = _states()
    recovered = clean.clone()
    east_through = channel_index("E", "T")
    recovered[..., east_through, 0] += 2.0  # pressure of E_T overstated everywhere
    bias = channel_bias(clean, recovered, valid)
    assert bias[east_through, 0] == pytest.approx(2.0)
    assert bias[east_through, 1] == pytest.approx(0.0)
    assert torch.count_nonzero(bias) == 1
    pressure = phase_pressure_bias(clean, recovered, MATRIX, 0, phase_availability(valid, MATRIX))
    assert pressure.tolist() == pytest.approx([2.0, 0.0, 0.0, 0.0])  # WT_ET serves E_T; no other phase does


def test_identical_states_agree_fully_and_have_no_bias():
    clean, valid = _states()
    available = phase_availability(valid, MATRIX)
    assert torch.equal(channel_bias(clean, clean.clone(), valid), torch.zeros(12, 2, dtype=torch.float64))
    scores = phase_pressures(clean, MATRIX, 0)
    assert pressure_order_agreement(scores, scores.clone(), available) == 1.0
    control = ControlFidelity(MATRIX, available, FEATURES, rule_based_deciders(MATRIX, available, FEATURES))
    for state in clean:
        control.update(_td(state, valid), state, {"observed": state.clone(), "received": state.clone()})
    summary = control.summary()
    assert summary["observed_channel_bias_abs"] == 0.0 and summary["observed_pressure_bias_abs"] == 0.0
    assert summary["observed_pressure_order"] == 1.0
    assert summary["observed_agreement"] == {"advanced_max_pressure": 1.0, "pressure_top1": 1.0}


def test_a_swap_that_flips_max_pressure_lowers_the_agreement():
    valid = torch.ones(2, 12, dtype=torch.bool)
    clean = torch.zeros(2, 12, 1)
    clean[:, channel_index("N", "T"), 0] = 5.0  # NT_ST leads at both intersections
    clean[:, channel_index("W", "T"), 0] = 1.0
    recovered = clean.clone()
    recovered[0, [channel_index("N", "T"), channel_index("W", "T")]] = clean[0, [channel_index("W", "T"), channel_index("N", "T")]]
    mp = MaxPressure(MATRIX, pressure_index=0)
    assert decision_agreement(mp(clean)[1], mp(recovered)[1]) == 0.5
    scores = phase_pressures(clean, MATRIX, 0), phase_pressures(recovered, MATRIX, 0)
    assert pressure_order_agreement(*scores) < 1.0
    policy = TensorDictModule(mp, in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION_VALUE, keys.ACTION])
    control = ControlFidelity(MATRIX, None, ("pressure",), {"max_pressure": policy_decider(policy)})
    control.update(_td(clean, valid), clean, {"observed": recovered, "received": clean})
    summary = control.summary()
    assert summary["observed_agreement"] == {"max_pressure": 0.5}
    assert summary["received_agreement"] == {"max_pressure": 1.0}
    assert summary["observed_pressure_bias"] == pytest.approx([2.0, -2.0, 0.0, 0.0])  # +4 -4 at one of two intersections


def test_invalid_channels_are_left_out():
    clean, valid = _states()
    recovered = clean.clone()
    recovered[:, 0, :3] = 50.0  # made-up values where intersection 0 has no west approach
    assert torch.equal(channel_bias(clean, recovered, valid), torch.zeros(12, 2, dtype=torch.float64))
    nowhere = valid.clone()
    nowhere[:, 0] = False
    assert torch.isnan(channel_bias(clean, recovered, nowhere)[0]).all()
    control = ControlFidelity(MATRIX, None, FEATURES, {})
    control.update(_td(clean[0], nowhere), clean[0], {"observed": recovered[0], "received": clean[0]})
    summary = control.summary()
    assert summary["observed_channel_bias"][0] is None and summary["observed_channel_bias_abs"] == 0.0
    assert "observed_agreement" not in summary  # no decider, nothing claimed


def test_a_recovery_that_shrinks_has_a_gain_below_one():
    from mdrc_rl.runs.fidelity import gain_and_spread, moment_sums

    g = torch.Generator().manual_seed(0)
    clean = torch.rand(50, 3, 12, 2, generator=g) * 5
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[0, :4] = False
    shrunk = 0.3 * clean + 0.7 * clean.mean()
    shrunk[:, 0, :4] = 99.0  # missing channels do not count
    gain, spread = gain_and_spread(moment_sums(clean, shrunk, valid))
    assert gain == pytest.approx([0.3, 0.3], abs=1e-4) and spread == pytest.approx([0.3, 0.3], abs=1e-4)
    assert gain_and_spread(moment_sums(torch.ones(2, 3, 12, 2), clean[:2], valid)) == ([None, None], [None, None])
    record = {"format": "mdrc_rl.record", "format_version": 1, "key": "0" * 64, "config": {},
              "result": {**example_result("episode"), "observed_gain": [0.3, None], "observed_spread": [0.3, None]}}  # fmt: skip
    assert record_problems("episode", record) == []
    assert "observed_gain" in record_problems("episode", {**record, "result": {**record["result"], "observed_gain": [math.nan]}})[0]


def test_shapes_that_disagree_are_refused():
    clean, valid = _states()
    with pytest.raises(ValueError, match="expected the same shape"):
        channel_bias(clean, clean[..., :1], valid)
    with pytest.raises(ValueError, match="does not cover"):
        channel_bias(clean, clean, valid[:, :6])


def test_the_summary_is_a_valid_record_and_old_records_stay_valid():
    clean, valid = _states()
    available = phase_availability(valid, MATRIX)
    control = ControlFidelity(MATRIX, available, FEATURES, rule_based_deciders(MATRIX, available, FEATURES))
    gen = torch.Generator().manual_seed(1)
    for state in clean:
        noisy = state + torch.randn(state.shape, generator=gen)
        control.update(_td(state, valid), state, {"observed": noisy, "received": noisy})
    result = example_result("fidelity", **json.loads(json.dumps(control.summary())))
    record = {"format": "mdrc_rl.record", "format_version": 1, "key": "0" * 64, "config": {}, "result": result}
    assert record_problems("fidelity", record) == []
    assert record_problems("fidelity", {**record, "result": example_result("fidelity")}) == []  # made before: valid
    bad = {**result, "observed_agreement": {"advanced_max_pressure": 1.5}}
    assert "observed_agreement" in record_problems("fidelity", {**record, "result": bad})[0]


@pytest.mark.parametrize("controller", ["advanced_max_pressure", "advanced_mplight"])
def test_a_closed_loop_episode_records_its_controllers_agreement(grid2x2, controller):
    from mdrc_rl.runs.episode import run_episode

    spec = controller if controller == "advanced_max_pressure" else {"name": controller, "transfer_from": "jinan_1"}
    out = run_episode(grid2x2, spec, 0, attack={"name": "gaussian", "scale": 3.5}, progress=False, episode_seconds=150)
    assert set(out["observed_agreement"]) == {"advanced_max_pressure", "pressure_top1", controller}
    assert 0.0 <= out["observed_agreement"][controller] < 1.0
    assert out["observed_agreement"] == out["received_agreement"]  # no defense: the controller saw what was received
    assert len(out["observed_pressure_bias"]) == 4 and len(out["observed_channel_bias"]) == 12
    # noise of 3.5 on light traffic: what the controller reads spreads far more than the clean state
    assert len(out["observed_gain"]) == 2 and all(s > 2.0 for s in out["observed_spread"])
    record = {"format": "mdrc_rl.record", "format_version": 1, "key": "0" * 64, "config": {}, "result": out}
    assert record_problems("episode", json.loads(json.dumps(record))) == []


# ------------------------------------------------------------------ ranking metrics by ATT


def test_rank_correlations_on_hand_made_values():
    assert spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert kendall_tau([1, 2, 3, 4], [1, 2, 3, 4]) == pytest.approx(1.0)
    assert math.isnan(kendall_tau([1, 1, 1], [1, 2, 3]))


def _episode(store: ResultStore, city: str, attack: str, defense: str, seed: int, att: float, mae: float, agreement: float):
    config = {"scenario": {"name": city}, "env": {}, "controller": {"name": "advanced_max_pressure"},
              "attack": {"name": attack}, "defense": {"name": defense}, "seed": seed}  # fmt: skip
    result = example_result("episode", scenario=city, controller="advanced_max_pressure", attack=attack, defense=defense,
                            seed=seed, att=att, observed_mae=mae,
                            observed_agreement={"advanced_max_pressure": agreement})  # fmt: skip
    return store.put("episode", config, result, f"{city}__{attack}__{defense}__{seed}")


def test_ranking_over_a_small_store(tmp_path):
    store = ResultStore(tmp_path)
    # jinan_1: MAE orders the three defenses like ATT; cologne8: the other way round. Agreement is right in both.
    records = []
    for city, maes in (("jinan_1", (3.0, 1.0, 2.0)), ("cologne8", (1.0, 3.0, 2.0))):
        for defense, att, mae, agreement in zip(("none", "mdrc", "kalman"), (300.0, 200.0, 250.0), maes, (0.5, 0.9, 0.7), strict=True):
            records.append(_episode(store, city, "gaussian", defense, 0, att, mae, agreement))
    records.append(_episode(store, "jinan_1", "none", "none", 0, 150.0, 0.0, 1.0))  # clean: no cell
    cells = episode_cells(records)
    assert sorted(key.scenario for key in cells) == ["cologne8", "jinan_1"]
    mae = rank_against_att(cells, "mae")
    assert (mae.cells, mae.points, mae.kendall, mae.pairwise, mae.positive) == (2, 6, 0.0, 0.0, 0.5)
    agreement = rank_against_att(cells, "1-agreement(own)")
    assert (agreement.kendall, agreement.spearman, agreement.positive) == (1.0, 1.0, 1.0)
    assert rank_against_att(cells, "pressure_bias").cells == 0  # not measured: no cell claimed
    with pytest.raises(ValueError, match="unknown metric"):
        rank_against_att(cells, "nope")


def test_gain_and_spread_rank_as_their_distance_from_passing_the_state_at_its_size():
    from mdrc_rl.runs.metric_ranking import METRICS

    gain, spread = METRICS["|1-gain|"][1], METRICS["|log spread|"][1]
    assert gain({"observed_gain": [1.0, 1.0]}, "amp") == 0.0
    assert gain({"observed_gain": [0.2, 1.4]}, "amp") == pytest.approx(0.6)  # shrinking and amplifying both count
    assert spread({"observed_spread": [0.5, 2.0]}, "amp") == pytest.approx(math.log(2.0))  # half and double: equally far
    assert spread({"observed_spread": [0.0, 1.0]}, "amp") is None  # a constant reading has no log spread: not measured
    assert gain({"observed_mae": 1.0}, "amp") is None and gain({"observed_gain": [float("nan")]}, "amp") is None
    cells = {CellKey("jinan_1", "amp", "gaussian"): [({"observed_gain": [g]}, att) for g, att in ((0.2, 130.0), (0.9, 110.0), (1.6, 120.0))]}
    assert rank_against_att(cells, "|1-gain|").kendall == pytest.approx(1.0)


def test_replay_cells_join_on_the_defense_and_average_the_seeds(tmp_path):
    store = ResultStore(tmp_path)
    episodes = [_episode(store, "jinan_1", "gaussian", d, s, att + s, 0.0, 1.0)
                for d, att in (("none", 300.0), ("mdrc", 200.0)) for s in (0, 1)]  # fmt: skip
    recording = {"scenario": {"name": "jinan_1"}, "env": {}, "controller": {"name": "advanced_max_pressure"}}
    fidelity = [{"config": {"recording": recording, "attack": {"name": "gaussian"}, "defense": {"name": d}},
                 "result": {"observed_mae": mae}} for d, mae in (("none", 3.0), ("mdrc", 1.0), ("kalman", 2.0))]  # fmt: skip
    cells = replay_cells(fidelity, episodes)
    (key, members), = cells.items()
    assert key == CellKey("jinan_1", "advanced_max_pressure", '{"name":"gaussian"}', "seeds 0,1")
    assert [(r["observed_mae"], att) for r, att in members] == [(3.0, 300.5), (1.0, 200.5)]  # kalman has no ATT


def test_the_script_writes_the_page_from_a_store(tmp_path):
    store = ResultStore(tmp_path / "store")
    for city in ("jinan_1", "cologne8"):
        for defense, att, mae in (("none", 300.0, 3.0), ("mdrc", 200.0, 1.0), ("kalman", 250.0, 2.0)):
            _episode(store, city, "gaussian", defense, 0, att, mae, 1.0 - mae / 10)
    script = load_script("metric_vs_att")
    report, figure = tmp_path / "page.md", tmp_path / "figures" / "f.png"
    assert script.main(["--store", str(tmp_path / "store"), "--report", str(report), "--figure", str(figure)]) == 0
    page = report.read_text()
    assert "| mae | 2 | 6 | +1.00 | +1.00 | +1.00 | 100% |" in page
    # Without the undefended member a cell keeps 2 defenses: too few to rank, so the defenses-only table is empty.
    assert "| mae | 0 | 0 | – | – | – | – | – |" in page.split("without the undefended member")[1]
    assert figure.is_file()


def test_the_held_out_fidelity_of_training_says_what_predicts_control():
    from mdrc_rl.trainers.windows import held_out_fidelity

    clean, valid = _states()
    windows = {"states": torch.stack([clean[:-1], clean[1:]], dim=1),  # (4 windows, 2 decisions, N, 12, 2)
               "phases": torch.eye(8)[torch.zeros(4, 2, N, dtype=torch.long)],
               "valid": valid.expand(4, N, 12)}  # fmt: skip

    class Perfect:
        """A recovery that returns the clean state (the last one of each window)."""

        features = FEATURES

        def denoise(self, noisy, history, phase, valid, noise_std):
            return windows["states"][:, -1]

    out = held_out_fidelity(Perfect(), windows, generator=torch.Generator().manual_seed(0))
    assert out["recovered_mae"] == 0.0 and out["recovered_pressure_bias_abs"] == 0.0 and out["recovered_agreement_amp"] == 1.0
    assert out["noisy_agreement_amp"] < 1.0 and out["noisy_pressure_bias_abs"] > 0.0


def test_run_fidelity_computes_again_a_stored_result_that_lacks_a_field(tmp_path, monkeypatch):
    import mdrc_rl.collectors
    from mdrc_rl.studies import recovery_report

    calls = []

    def replay(data, attack, defense, seed=0, controllers=None):
        calls.append(attack["name"])
        return example_result("fidelity", observed_agreement={"advanced_max_pressure": 0.5})

    monkeypatch.setattr(recovery_report, "fidelity_run", replay)
    monkeypatch.setattr(recovery_report, "recording", lambda store, rec, progress: tmp_path)
    monkeypatch.setattr(recovery_report, "shipped_learned_controllers", lambda scenario: {})
    monkeypatch.setattr(mdrc_rl.collectors, "load_training_data", lambda path: {})
    store = ResultStore(tmp_path)
    args = (store, ["jinan_1"], ["gaussian:scale=3.5"], {"none": "none"}, "advanced_max_pressure", 0)
    first = recovery_report.run_fidelity(*args, progress=False)
    (config_result,) = first.values()
    assert calls == ["gaussian"] and "observed_agreement" in config_result
    old = example_result("fidelity")  # a record made before the control fidelity
    path = next((tmp_path / "fidelity").glob("*.json"))
    record = json.loads(path.read_text())
    path.write_text(json.dumps({**record, "result": old}))
    assert list(recovery_report.run_fidelity(*args, progress=False).values()) == [old]  # reused as it is
    assert calls == ["gaussian"]
    again = recovery_report.run_fidelity(*args, progress=False, fields=("observed_agreement",))
    assert calls == ["gaussian", "gaussian"] and "observed_agreement" in next(iter(again.values()))
