"""What a stored record must hold to be reused: its envelope and, per kind, its result's schema.

A record read from a store is data from disk, not from this process: it may have been
edited, truncated, written by other code or copied from someone else. :func:`record_problems`
lists what is wrong with one (an empty list: it may be reused); the store reports a record
with problems by its path and computes it again, so a bad record never reaches a table.

The kinds and their results, as the committed stores (``docs/results/store``,
``docs/results/models``) hold them:

- ``episode``: one closed-loop episode (:func:`mdrc_rl.runs.run_episode`): its names
  (scenario, controller, attack, defense: strings), seed and counts (non-negative
  integers), times and travel times (finite, non-negative), per-class ATT, fidelity of what
  the controller saw (PSNR may be ``+inf``, a perfect copy; a phase bias may be negative),
  the defense's shares (in [0, 1]) and sanity flags (counts).
- ``fidelity``: one open-loop replay of a recording through an attack and a defense: MAE and
  RMSE (finite, >= 0), PSNR (finite or ``+inf``), phase bias (finite).
- Both, in records made since the control fidelity (:mod:`mdrc_rl.runs.fidelity`; older
  records lack these fields and stay valid): per-channel and per-phase-pressure signed
  biases (lists of finite numbers, null where a channel or phase exists nowhere), their mean
  absolute values (>= 0), the pressure-order share and the decision agreement per
  controller (shares in [0, 1]).
- ``trajectories``: a clean recording (an artefact): the states' ``shape`` (non-negative
  integers) and their finite ``min`` <= ``max``.
- ``recovery_model``: a trained model (an artefact): ``train_seconds`` (finite, >= 0, or null).

A kind not listed (a demo's, a test's) has its envelope checked only.

Examples:
    >>> record = {"format": "mdrc_rl.record", "format_version": 1, "key": "0" * 64, "label": "x",
    ...           "config": {"seed": 0}, "artefact_sha256": "0" * 64, "result": {"train_seconds": -1.0}}
    >>> record_problems("recovery_model", record)
    ['result.train_seconds is -1.0: expected a finite number >= 0 (or null)']
    >>> record_problems("demo", {**record, "result": "anything"})
    []
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

FORMAT = "mdrc_rl.record"
FORMAT_VERSION = 1

_HEX64 = frozenset("0123456789abcdef")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value) -> bool:
    return _number(value) and math.isfinite(value)


def _count(value) -> str | None:
    return None if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else "expected an integer >= 0"


def _non_negative(value) -> str | None:
    return None if _finite(value) and value >= 0 else "expected a finite number >= 0"


def _optional_non_negative(value) -> str | None:
    return None if value is None or (_finite(value) and value >= 0) else "expected a finite number >= 0 (or null)"


def _share(value) -> str | None:
    return None if _finite(value) and 0 <= value <= 1 else "expected a share in [0, 1]"


def _signed(value) -> str | None:
    return None if _finite(value) else "expected a finite number"


def _psnr(value) -> str | None:
    return None if _number(value) and (math.isfinite(value) or value == math.inf) else "expected a finite number or +inf"


def _shares(value) -> str | None:
    if isinstance(value, Mapping) and all(isinstance(k, str) and _share(v) is None for k, v in value.items()):
        return None
    return "expected a mapping of controller name to a share in [0, 1]"


def _signed_or_null(value) -> bool:
    return value is None or _finite(value)


def _biases(value) -> str | None:
    """A per-phase list of finite numbers (null: the phase exists nowhere), or per channel a list of them per feature."""
    ok = isinstance(value, list) and all(
        _signed_or_null(v) or (isinstance(v, list) and all(_finite(x) for x in v)) for v in value)
    return None if ok else "expected a list of finite numbers (or null), or of lists of them"


def _text(value) -> str | None:
    return None if isinstance(value, str) else "expected a string"


def _counts(value) -> str | None:
    if isinstance(value, Mapping) and all(_count(v) is None for v in value.values()):
        return None
    return "expected a mapping of integers >= 0"


def _nan(value) -> bool:
    return isinstance(value, float) and math.isnan(value)


def _per_class(value) -> str | None:
    if not isinstance(value, Mapping):
        return "expected a mapping of vehicle class to its metrics"
    for name, metrics in value.items():
        if not isinstance(metrics, Mapping):
            return f"class {name!r}: expected a mapping of its metrics"
        if _count(metrics.get("n")) is not None:
            return f"class {name!r} n is {metrics.get('n')!r}: expected an integer >= 0"
        for key in ("att", "awt"):
            # NaN: no vehicle of the class (att: none planned; awt: none entered, which is not counted per class)
            undefined = _nan(metrics.get(key)) and (key == "awt" or metrics["n"] == 0)
            if key in metrics and not undefined and _non_negative(metrics[key]) is not None:
                return f"class {name!r} {key} is {metrics[key]!r}: {_non_negative(metrics[key])}"
    return None


def _shape(value) -> str | None:
    ok = isinstance(value, list) and all(_count(v) is None for v in value)
    return None if ok else "expected a list of integers >= 0"


Check = Callable[[object], "str | None"]


def _fidelity_fields(prefixes: tuple[str, ...]) -> dict[str, Check]:
    out: dict[str, Check] = {}
    for prefix in prefixes:
        out |= {f"{prefix}_mae": _non_negative, f"{prefix}_rmse": _non_negative, f"{prefix}_psnr": _psnr,
                f"{prefix}_phase_bias": _signed}  # fmt: skip
    for prefix in (p for p in prefixes if p != "masked"):  # the control fidelity (runs/fidelity.py), measured for observed and received
        out |= {f"{prefix}_channel_bias": _biases, f"{prefix}_channel_bias_abs": _non_negative,
                f"{prefix}_pressure_bias": _biases, f"{prefix}_pressure_bias_abs": _non_negative,
                f"{prefix}_pressure_order": _share, f"{prefix}_agreement": _shares,
                f"{prefix}_gain": _biases, f"{prefix}_spread": _biases}  # fmt: skip
    return out


#: Per kind: (required result fields, the check of every known field). A field not listed is left as it is.
SCHEMAS: dict[str, tuple[tuple[str, ...], dict[str, Check]]] = {
    "episode": (
        ("scenario", "controller", "attack", "defense", "seed", "decisions", "att", "att_bench", "throughput",
         "mean_waiting_vehicles", "awt", "teleports", "vehicles_planned", "vehicles_entered", "sim_seconds"),
        {
            **dict.fromkeys(("scenario", "controller", "attack", "defense"), _text),
            **dict.fromkeys(("seed", "decisions", "throughput", "teleports", "vehicles_planned", "vehicles_entered",
                             "trust_clamped", "inconsistent", "stuck_zero", "silent_busy", "conservation_cut",
                             "loop_tamper", "silent_crossing"), _count),  # fmt: skip
            **dict.fromkeys(("att", "att_bench", "sumo_duration_arrived", "mean_waiting_vehicles", "awt", "sim_seconds",
                             "wall_seconds", "attack_seconds_per_decision", "defense_seconds_per_decision"),
                            _non_negative),  # fmt: skip
            **dict.fromkeys(("denoised_share", "capped_share", "decisions_changed"), _share),
            **_fidelity_fields(("observed", "received", "masked")),
            "per_class": _per_class,
            "sanity_flags": _counts,
        },
    ),
    "fidelity": (
        ("observed_mae", "observed_rmse", "observed_psnr", "received_mae", "received_rmse", "received_psnr"),
        _fidelity_fields(("observed", "received", "masked")),
    ),
    "trajectories": (("shape", "min", "max"), {"shape": _shape, "min": _signed, "max": _signed}),
    "recovery_model": (("train_seconds",), {"train_seconds": _optional_non_negative}),
}

#: Episode metrics that are a mean over vehicles or decisions, by the count they divide by: NaN (undefined)
#: only when that count is 0 (an episode in which no vehicle was planned, entered or arrived).
UNDEFINED_WHEN_ZERO = {"att": "vehicles_planned", "att_bench": "vehicles_entered", "awt": "vehicles_entered",
                       "sumo_duration_arrived": "throughput", "mean_waiting_vehicles": "decisions"}  # fmt: skip

#: The kinds whose records stand for an artefact beside them (and so hold its sha256).
ARTEFACT_KINDS = frozenset({"trajectories", "recovery_model"})


def _envelope_problems(record: Mapping) -> list[str]:
    problems = []
    if record.get("format") != FORMAT:
        problems.append(f"format is {record.get('format')!r}: expected {FORMAT!r}")
    if record.get("format_version") != FORMAT_VERSION:
        problems.append(f"format_version is {record.get('format_version')!r}: expected {FORMAT_VERSION}")
    key = record.get("key")
    if not (isinstance(key, str) and len(key) == 64 and set(key) <= _HEX64):
        problems.append(f"key is {key!r}: expected 64 hex digits")
    if not isinstance(record.get("config"), Mapping):
        problems.append("config is missing or not a mapping")
    if not isinstance(record.get("label", ""), str):
        problems.append("label is not a string")
    commit = record.get("git_commit")
    if commit is not None and not isinstance(commit, str):
        problems.append(f"git_commit is {commit!r}: expected a string or null")
    version = record.get("code_version", 1)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        problems.append(f"code_version is {version!r}: expected an integer >= 1")
    if "result" not in record:
        problems.append("result is missing")
    return problems


def record_problems(kind: str, record) -> list[str]:
    """What is wrong with a record read from a store for ``kind`` (empty: it may be reused).

    Args:
        kind: The record's kind (its folder in the store).
        record: The parsed JSON of the record file.

    Returns:
        One line per problem, naming the field, its value and what was expected.
    """
    if not isinstance(record, Mapping):
        return [f"the record is a {type(record).__name__}: expected a JSON object"]
    problems = _envelope_problems(record)
    if kind in ARTEFACT_KINDS:
        sha = record.get("artefact_sha256")
        if not (isinstance(sha, str) and len(sha) == 64 and set(sha) <= _HEX64):
            problems.append(f"artefact_sha256 is {sha!r}: expected 64 hex digits")
    if kind not in SCHEMAS or "result" not in record:
        return problems
    result = record["result"]
    if not isinstance(result, Mapping):
        return [*problems, f"result is a {type(result).__name__}: expected a mapping"]
    required, checks = SCHEMAS[kind]
    problems += [f"result.{k} is missing" for k in required if k not in result]
    for key, check in checks.items():
        undefined = kind == "episode" and key in UNDEFINED_WHEN_ZERO and _nan(result.get(key))
        if undefined and result.get(UNDEFINED_WHEN_ZERO[key]) == 0:
            continue
        if key in result and (why := check(result[key])) is not None:
            problems.append(f"result.{key} is {result[key]!r}: {why}")
    if kind == "trajectories" and not problems and result["min"] > result["max"]:
        problems.append(f"result.min {result['min']!r} is above result.max {result['max']!r}")
    return problems


def example_result(kind: str, **values) -> dict:
    """A small valid result of ``kind`` (for examples and tests), with ``values`` set.

    Examples:
        >>> example_result("episode", att=101.5)["att"], record_problems("episode", {
        ...     "format": FORMAT, "format_version": 1, "key": "0" * 64, "config": {}, "result": example_result("episode")})
        (101.5, [])
    """
    base: dict = {
        "episode": {"scenario": "grid2x2", "controller": "fixed_time", "attack": "none", "defense": "none", "seed": 0,
                    "decisions": 2, "att": 1.0, "att_bench": 1.0, "throughput": 1, "mean_waiting_vehicles": 0.0,
                    "awt": 0.0, "teleports": 0, "vehicles_planned": 1, "vehicles_entered": 1, "sim_seconds": 30.0,
                    "per_class": {"regular": {"att": 1.0, "n": 1, "awt": 0.0}}},
        "fidelity": {f"{role}_{metric}": 1.0 for role in ("observed", "received") for metric in ("mae", "rmse", "psnr")},
        "trajectories": {"shape": [1, 2, 4, 12, 2], "min": 0.0, "max": 1.0},
        "recovery_model": {"train_seconds": 1.0},
    }.get(kind, {})  # fmt: skip
    return {**base, **values}
