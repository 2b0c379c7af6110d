"""The research-question index (``mdrc rq-index``): its cells are the published studies' cells, its intervals and
paired verdicts are what the seeds say, and the counts follow them."""

from __future__ import annotations

from pathlib import Path

from mdrc_rl.configs import option_from_spec
from mdrc_rl.runs.config import load_config, register_command
from mdrc_rl.runs.store import ResultStore, canonical
from mdrc_rl.studies import rq_index

REPO = Path(__file__).resolve().parents[1]


def _cfg(tmp_path, *overrides):
    register_command(rq_index.COMMAND.config_name, rq_index.COMMAND.config)
    return load_config("rq_index", [f"report={tmp_path / 'README.md'}", "progress=false", *overrides])


def test_the_headline_cells_are_the_records_the_defenses_and_meta_studies_published(tmp_path):
    """Seeds 0-2 of every headline cell are found in the committed store: the index reruns none of them."""
    cfg = _cfg(tmp_path)
    store = ResultStore(REPO / "docs/results/store")
    tables = rq_index.run(cfg, store, ResultStore(REPO / "docs/results/models"), compute=False)
    assert set(tables) == {"RQ1", "RQ2", "RQ3"}
    for rq, table in tables.items():
        for city, attack in table["rows"]:
            assert set(table["clean"][city]) >= {0, 1, 2}, (rq, city)
            for label in table["columns"]:
                found = table["att"].get((city, canonical(attack), label), {})
                assert set(found) >= {0, 1, 2}, (rq, city, attack, label, sorted(found))


def _table(a: dict[int, float], b: dict[int, float]) -> dict:
    attack = option_from_spec("attack", "gaussian:scale=3.5")
    key = canonical(attack)
    return {"rows": [("jinan_1", attack)], "columns": {"a": {}, "b": {}},
            "att": {("jinan_1", key, "a"): a, ("jinan_1", key, "b"): b}, "clean": {"jinan_1": dict.fromkeys(a, 100.0)}}  # fmt: skip


def test_paired_verdicts_and_counts_follow_the_seeds(tmp_path):
    # a is 3 s lower on every seed but seed 1: at seeds 0-2 the paired interval includes 0, at 0-4 it does not
    b = {s: 300.0 + 10 * s for s in range(5)}
    a = {s: b[s] - (0.0 if s == 1 else 3.0) for s in range(5)}
    d5, d3 = rq_index.compare(a, b, range(5)), rq_index.compare(a, b, range(3))
    assert rq_index.verdict(d5) == "lower" and rq_index.verdict(d3) == "within"
    assert d5[3] == 5 and abs(d5[0] - 100 * (-2.4) / 320.0) < 1e-9  # the mean of the per-seed differences, % of b's mean
    cfg = _cfg(tmp_path, "comparisons={RQ1: [[a, b]]}", f"bench={tmp_path / 'none.json'}")
    page = rq_index.render(cfg, {"RQ1": _table(a, b)}, "mdrc rq-index")
    assert "| a − b | jinan_1 | Gaussian 3.5 | -0.8% [-1.3, -0.2] | lower | within |" in page
    assert "| RQ1 | a − b | 1 | 1 / 0 / 0 | 0 / 0 / 1 | 1 |" in page
    assert "| jinan_1 | Gaussian 3.5 | 317.6 [298.5, 336.7] (3.18×) | 320.0 [300.4, 339.6] (3.20×) |" in page  # overlapping, yet paired: lower
    assert "Not measured yet" in page and (tmp_path / "figures" / "rq_index.png").is_file()


def test_a_cell_missing_seeds_says_so_and_a_single_seed_has_no_interval():
    assert rq_index.interval_cell({0: 300.0, 2: 310.0}, [0, 1, 2]) == "305.0 [241.5, 368.5] (seeds: 2 of 3)"
    assert rq_index.compare({0: 1.0}, {0: 2.0}, [0, 1]) is None
    assert rq_index.verdict(None) == "not measured"
