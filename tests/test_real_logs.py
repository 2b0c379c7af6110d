"""Real controller logs: the check values of shared/data/real/README.md, binning, and corrupt files."""

from __future__ import annotations

import csv
import shutil
from datetime import datetime

import pytest
import torch

from mdrc_rl import keys
from mdrc_rl.data import (
    SIGNAL_6387,
    SIGNAL_7115,
    PhaseState,
    detector_counts,
    movement_counts,
    movement_map,
    phase_states,
    read_event_log,
    real_log_path,
    to_tensordict,
    vendored,
)
from mdrc_rl.layout import CHANNEL_NAMES, channel_index

DAY = datetime(2023, 6, 14)
HEADER_6387 = "SignalIdentifier,TimeStamp,EventCode,EventParam\n"
HEADER_7115 = "LocationIdentifier,EventCode,EventParam,Timestamp\n"


def at(hour: int, minute: int = 0) -> datetime:
    return DAY.replace(hour=hour, minute=minute)


@pytest.fixture(scope="module")
def log_6387():
    return read_event_log(real_log_path("udot_6387"))


@pytest.fixture(scope="module")
def log_7115():
    return read_event_log(real_log_path("udot_7115"))


# ---- signal 6387 -------------------------------------------------------------------------


def test_6387_rows_and_codes(log_6387):
    assert log_6387.signal == "6387"
    assert log_6387.code.numel() == 16_138
    assert (log_6387.code == 82).sum() == 16_131
    assert (log_6387.code == 131).sum() == 7
    assert set(log_6387.code.tolist()) == {82, 131}  # no detector-off, no phase events
    # The plan changes sit at the end of the file but run from 00:00, so sorting moves them
    # and the log starts at midnight; the detectors run 12:00:01.4 to 23:59:44.8.
    assert log_6387.start == DAY
    assert bool((log_6387.time.diff() >= 0).all())
    detector_times = log_6387.time[log_6387.code == 82]
    assert detector_times.min().item() == pytest.approx(12 * 3600 + 1.4)
    assert detector_times.max().item() == pytest.approx(23 * 3600 + 59 * 60 + 44.8)


def test_6387_counts_16_to_17_per_detector(log_6387):
    expected = {21: 50, 22: 120, 23: 156, 30: 68, 31: 755, 32: 254,
                39: 182, 40: 72, 41: 30, 48: 36, 49: 154, 50: 99}  # fmt: skip
    counts = detector_counts(log_6387, list(expected), at(16), 3600)
    assert counts.shape == (3600, 12)
    assert dict(zip(expected, counts.sum(0).int().tolist(), strict=True)) == expected
    # README: only 4.6 % of the (second, channel) cells are non-zero, at most 2 per second.
    assert counts.max().item() == 2
    assert round((counts > 0).float().mean().item(), 3) == 0.046  # 0.04553


def test_6387_movement_channels_16_to_17(log_6387):
    counts = movement_counts(log_6387, SIGNAL_6387, at(16), 3600).sum(0)
    got = dict(zip(CHANNEL_NAMES, counts.int().tolist(), strict=True))
    assert got == {"W_L": 68, "W_T": 755 + 254, "W_R": 0,  # EB (inferred): 30 | 31 + 32
                   "E_L": 50, "E_T": 120 + 156, "E_R": 0,  # WB (confirmed): 21 | 22 + 23
                   "N_L": 36, "N_T": 154 + 99, "N_R": 0,  # SB (inferred): 48 | 49 + 50
                   "S_L": 182, "S_T": 72 + 30, "S_R": 0}  # NB (inferred): 39 | 40 + 41  # fmt: skip
    assert [CHANNEL_NAMES[c] for c, v in enumerate(SIGNAL_6387.valid) if not v] == [
        "W_R",
        "E_R",
        "N_R",
        "S_R",
    ]


def test_6387_westbound_through_total_is_udots(log_6387):
    """UDOT's test expects 2494 WB through vehicles 12:00-23:59: detectors 22 (T) + 23 (TR)."""
    e_t = channel_index("E", "T")
    total = movement_counts(log_6387, SIGNAL_6387, at(12), 12 * 3600 - 60)[:, e_t].sum().item()
    assert total == 2494
    per_detector = detector_counts(log_6387, [22, 23], at(12), 12 * 3600 - 60).sum(0).tolist()
    assert per_detector == [1003, 1491]  # neither lane alone is UDOT's figure
    # The last minute holds no WB through event, so 12:00-24:00 gives the same total.
    assert movement_counts(log_6387, SIGNAL_6387, at(12), 12 * 3600)[:, e_t].sum().item() == 2494


def test_6387_westbound_peak_hour_and_phf(log_6387):
    """Peak hour 14:30-15:30, volume 341, PHF 0.89 (UDOT's test): 15-min steps over 12:00-24:00."""
    e_t = channel_index("E", "T")
    quarters = movement_counts(log_6387, SIGNAL_6387, at(12), 12 * 3600, bin_s=900)[:, e_t]
    hours = quarters.unfold(0, 4, 1)  # every hour starting on a quarter
    sums = hours.sum(1)
    tied = (sums == sums.max()).nonzero().flatten().tolist()
    # 14:30-15:30 and 14:45-15:45 both hold 341; UDOT reports the first.
    assert [12 * 60 + 15 * i for i in tied] == [14 * 60 + 30, 14 * 60 + 45]
    best = tied[0]
    volume = hours[best].sum().item()
    assert volume == 341
    assert round(volume / (4 * hours[best].max().item()), 2) == 0.89


# ---- signal 7115 -------------------------------------------------------------------------


def test_7115_rows_and_span(log_7115):
    assert log_7115.signal == "7115"
    assert log_7115.code.numel() == 15_214
    assert log_7115.start == at(8)
    assert log_7115.end == pytest.approx(30 * 60 + 59.8)
    assert log_7115.time.diff().max().item() == pytest.approx(1.8)  # the longest gap


def test_7115_movement_counts_08_00_to_08_31(log_7115):
    counts = movement_counts(log_7115, SIGNAL_7115, at(8), 1860).sum(0).int().tolist()
    got = dict(zip(CHANNEL_NAMES, counts, strict=True))
    # README order NB, SB, EB, WB x L/T/R; in ours NB -> S, SB -> N, EB -> W, WB -> E.
    expected = {"S": (97, 94, 58), "N": (60, 191, 46), "W": (141, 207, 51), "E": (82, 127, 48)}
    assert got == {
        f"{a}_{t}": n for a, v in expected.items() for t, n in zip("LTR", v, strict=True)
    }
    assert all(SIGNAL_7115.valid)


def test_7115_map_agrees_with_the_detector_table():
    """Every lane-by-lane count (LLC) row of UDOT's table, and nothing else, is in the map."""
    compass = {"EB": "W", "WB": "E", "SB": "N", "NB": "S"}
    with open(real_log_path("udot_7115_detectors"), newline="", encoding="utf-8") as fh:
        rows = [r for r in csv.DictReader(fh) if r["detection_types"] == "LLC"]
    from_table: dict[str, set[int]] = {}
    for r in rows:
        c = channel_index(compass[r["direction"]], r["movement_type"])
        from_table.setdefault(CHANNEL_NAMES[c], set()).add(int(r["detector_channel"]))
        assert SIGNAL_7115.phases[c] == int(r["protected_phase"]), r
    assert from_table == {CHANNEL_NAMES[c]: set(d) for c, d in enumerate(SIGNAL_7115.detectors)}


def test_7115_phase_states_match_the_events(log_7115):
    """On a 0.1 s grid, each phase event's bin shows the state it begins; 08:10:00 is 4 + 8 green."""
    states = phase_states(log_7115, 0.0, 1860, bin_s=0.1)
    for code, state in ((1, PhaseState.GREEN), (8, PhaseState.YELLOW),
                        (10, PhaseState.RED_CLEARANCE), (11, PhaseState.RED)):  # fmt: skip
        mine = log_7115.code == code
        rows = torch.round(log_7115.time[mine] * 10).long()
        assert bool((states[rows, log_7115.param[mine] - 1] == state).all()), code
        # every change into the state on the grid is one such event
        entered = (states[1:] == state) & (states[:-1] != state)
        assert entered.sum().item() == mine.sum().item()
    at_0810 = phase_states(log_7115, at(8, 10), 1)[0].tolist()
    assert at_0810 == [0, 0, 0, 1, 0, 0, 0, 1]
    # 08:00:44.8: phase 1 ends red clearance as 2 turns green; 5 is still in red clearance.
    row = phase_states(log_7115, 44.8, 0.1, bin_s=0.1)[0].tolist()
    assert (
        row[0] == PhaseState.RED
        and row[1] == PhaseState.GREEN
        and row[4] == PhaseState.RED_CLEARANCE
    )


def test_7115_initial_states(log_7115):
    first = phase_states(log_7115, 0.0, 1)[0]
    assert first.tolist() == [PhaseState.UNKNOWN] * 8
    inferred = phase_states(log_7115, 0.0, 1, infer_initial=True)[0]
    assert inferred.tolist() == [0, 0, 0, 1, 0, 0, 0, 1]  # 4 and 8 turn yellow at 08:00:20.5
    later = phase_states(log_7115, 300.0, 60, infer_initial=True)
    assert torch.equal(later, phase_states(log_7115, 300.0, 60))  # only the start is inferred


# ---- binning -------------------------------------------------------------------------------


@pytest.mark.parametrize("bin_s", [10, 60, 0.5])
@pytest.mark.parametrize("name", ["6387", "7115"])
def test_coarse_bins_sum_the_one_second_bins(name, bin_s, log_6387, log_7115):
    log, channel_map, start, seconds = {
        "6387": (log_6387, SIGNAL_6387, at(16), 3600),
        "7115": (log_7115, SIGNAL_7115, at(8), 1860),
    }[name]
    fine = movement_counts(log, channel_map, start, seconds, bin_s=0.5)
    coarse = movement_counts(log, channel_map, start, seconds, bin_s=bin_s)
    assert coarse.shape == (round(seconds / bin_s), 12)
    assert torch.equal(fine.reshape(coarse.shape[0], -1, 12).sum(1), coarse)


def test_an_event_on_a_bin_edge_falls_in_the_bin_it_starts(tmp_path):
    path = tmp_path / "edge.csv"
    path.write_text(HEADER_6387 + "1,6/14/2023 8:00:00.0,82,5\n1,6/14/2023 8:00:00.3,82,5\n"
                    "1,6/14/2023 8:00:00.6,82,5\n1,6/14/2023 8:00:01.0,82,5\n")  # fmt: skip
    log = read_event_log(path)
    assert detector_counts(log, [5], 0.3, 0.6, bin_s=0.3)[:, 0].tolist() == [1.0, 1.0]
    assert detector_counts(log, [5], 0.0, 2, bin_s=1)[:, 0].tolist() == [3.0, 1.0]


def test_windows_are_checked(log_7115):
    with pytest.raises(ValueError, match="not a whole number of bins of 60 s"):
        movement_counts(log_7115, SIGNAL_7115, 0.0, 90, bin_s=60)
    with pytest.raises(ValueError, match="seconds must be a positive number"):
        movement_counts(log_7115, SIGNAL_7115, 0.0, 0)
    with pytest.raises(ValueError, match="lies outside"):
        movement_counts(log_7115, SIGNAL_7115, at(9), 60)
    with pytest.raises(ValueError, match="map is for signal '6387'.*signal '7115'"):
        movement_counts(log_7115, SIGNAL_6387, 0.0, 60)
    with pytest.raises(ValueError, match="unknown channel 'X_T'"):
        movement_map("1", {"X_T": [1]})


# ---- the TensorDict ------------------------------------------------------------------------


def test_tensordict_7115(log_7115):
    td = to_tensordict(log_7115, SIGNAL_7115, at(8), 1860, bin_s=10)
    assert td.batch_size == (186,)
    assert (
        td[keys.OBSERVATION].shape == (186, 1, 12, 1)
        and td[keys.OBSERVATION].dtype == torch.float32
    )
    assert td[keys.VALID].shape == (186, 1, 12) and bool(td[keys.VALID].all())
    assert td[keys.SIGNAL_STATE].shape == (186, 1, 8) and td[keys.SIGNAL_STATE].dtype == torch.int64
    assert td[keys.BIN_START].dtype == torch.float64 and td[keys.BIN_START][:3].tolist() == [
        0.0,
        10.0,
        20.0,
    ]
    assert (
        td[keys.OBSERVATION].sum().item()
        == 97 + 94 + 58 + 60 + 191 + 46 + 141 + 207 + 51 + 82 + 127 + 48
    )
    assert torch.equal(td[keys.SIGNAL_STATE][:, 0], phase_states(log_7115, at(8), 1860, bin_s=10))


def test_tensordict_6387_has_no_phases_unless_asked(log_6387):
    td = to_tensordict(log_6387, SIGNAL_6387, at(16), 3600)
    assert keys.SIGNAL_STATE not in td.keys(True)
    assert td[keys.VALID][0, 0].tolist() == list(SIGNAL_6387.valid)
    assert td[keys.BIN_START][0].item() == 16 * 3600
    forced = to_tensordict(log_6387, SIGNAL_6387, at(16), 60, phases=True)
    assert bool((forced[keys.SIGNAL_STATE] == PhaseState.UNKNOWN).all())


# ---- reading: both headers, and corrupt files ----------------------------------------------


def test_both_header_variants_read_the_same(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    a.write_text(HEADER_6387 + "9,6/14/2023 8:00:01.5,82,3\n9,6/14/2023 8:00:00.0,1,2\n")
    b.write_text(
        "\ufeff" + HEADER_7115.lower() + "9,82,3,6/14/2023 8:00:01.5\n9,1,2,6/14/2023 8:00:00\n\n"
    )
    la, lb = read_event_log(a), read_event_log(b)
    for x, y in zip(la[1:], lb[1:], strict=True):
        assert torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y
    assert la.code.tolist() == [1, 82] and la.time.tolist() == [0.0, 1.5]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", r"is empty: expected a header line"),
        ("\n\n", r"is empty"),
        (HEADER_6387, r"has a header but no events"),
        ("SignalIdentifier,TimeStamp,EventCode\n1,6/14/2023 8:00:00.0,82\n",
         r"line 1: missing column\(s\) eventparam; expected the columns SignalIdentifier"),
        (HEADER_6387 + "1,6/14/2023 8:00:00.0,82,5\n1,6/14/2023 8:0",
         r"line 3: expected 4 fields .* got 2: '1,6/14/2023 8:0' \(a truncated or corrupt line\)"),
        (HEADER_6387 + "1,6/14/2023 8:00:00.0,82,5\n1,6/31/2023 8:00:00.0,82,5\n",
         r"line 3: unparseable timestamp '6/31/2023 8:00:00.0'; expected M/D/YYYY H:MM:SS.f"),
        (HEADER_6387 + "1,14.06.2023 08:00,82,5\n", r"line 2: unparseable timestamp '14.06.2023 08:00'"),
        (HEADER_7115 + "1,8x,5,6/14/2023 8:00:00.0\n", r"line 2: EventCode '8x' is not a non-negative integer"),
        (HEADER_7115 + "1,82,-5,6/14/2023 8:00:00.0\n", r"line 2: EventParam '-5' is not a non-negative integer"),
        (HEADER_6387 + "1,6/14/2023 8:00:00.0,82,5\n2,6/14/2023 8:00:00.0,82,5\n",
         r"holds several signals \['1', '2'\]; choose one with signal="),
    ],
)  # fmt: skip
def test_corrupt_files_raise_a_clear_value_error(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as err:
        read_event_log(path)
    assert str(path) in str(err.value)


def test_a_truncated_copy_of_a_real_log_is_refused(tmp_path):
    data = real_log_path("udot_7115").read_bytes()
    path = tmp_path / "cut.csv"
    path.write_bytes(data[: len(data) // 2])  # cut mid-line
    with pytest.raises(
        ValueError, match=r"cut.csv, line \d+: expected 4 fields|cut.csv, line \d+: unparseable"
    ):
        read_event_log(path)


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(ValueError, match="no event log at"):
        read_event_log(tmp_path / "none.csv")
    path = tmp_path / "bin.csv"
    path.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(ValueError, match="is not a UTF-8 text file"):
        read_event_log(path)


def test_signal_filter(tmp_path):
    path = tmp_path / "two.csv"
    path.write_text(HEADER_6387 + "1,6/14/2023 8:00:00.0,82,5\n2,6/14/2023 8:00:02.0,82,6\n")
    assert read_event_log(path, signal="2").param.tolist() == [6]
    with pytest.raises(ValueError, match="no events of signal '3'"):
        read_event_log(path, signal="3")


# ---- the vendored files ----------------------------------------------------------------------


def test_vendored_files_are_checked_by_sha256(tmp_path, monkeypatch):
    for name, (file_name, _) in vendored.REAL_FILES.items():
        assert real_log_path(name).name == file_name
    shutil.copytree(vendored.REAL_DIR, tmp_path / "real")
    copy = tmp_path / "real" / "TMCEventcodes.csv"
    copy.write_bytes(copy.read_bytes().replace(b",82,31\n", b",82,32\n", 1))
    monkeypatch.setattr(vendored, "REAL_DIR", tmp_path / "real")
    with pytest.raises(ValueError, match="has sha256 .* expected cbd6b54c.*changed or damaged"):
        real_log_path("udot_6387")
    with pytest.raises(ValueError, match="unknown real log 'udot_1'"):
        real_log_path("udot_1")
