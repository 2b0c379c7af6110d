"""A fallback to the reading where the evidence is ambiguous, measured: does "never worse than no defense" hold?

Issue 26 asks for a defense whose output cannot be worse than doing nothing: where the evidence is ambiguous, fall
back to the reading. The rule measured here, on top of the deployable default before the tail test (``mdrc:model=jinan_2,eta=0.0,quiet_tail=0.0``), decision by
decision and intersection by intersection:

- the controller decides on the recovered state (``a_rec``) and on what arrived (``a_read``);
- where they differ, the reading's decision is kept when the evidence cannot tell them apart: the readings alone
  look like clean traffic (their own change since the last decision's reading, the blind estimate's median
  pooled over 4 decisions, is under its quiet level 1.5: no sign of noise in what arrived), and the recovery
  cannot rule ``a_read`` out (some state within ``RADIUS`` of the recovered one, per element, makes the controller
  choose it: 5 signed-gradient steps on its decision margin, through the controller only).

It wraps the controller, so every attack that queries the controller (MinQ, ``evade``) queries the rule too. Not a
library option: the rule hands its door to the cheapest structured attack, docs/hardening.md "Falling back to
the reading". Each cell's ATT (seeds 0-2) is written to ``docs/results/reading_fallback.json`` as it finishes (a
finished cell is not run again) and the page to ``docs/results/reading_fallback.md``; the columns without the
rule come from the store (``docs/results/store``). Run:
    python scripts/reading_fallback.py [--render-only]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile

import torch

import mdrc_rl.runs.episode as episode
from mdrc_rl import keys
from mdrc_rl.configs import option_from_spec
from mdrc_rl.configs.groups import DEFAULT_BEFORE_RANDOMIZED
from mdrc_rl.diffusion.noise_level import robust_noise_level
from mdrc_rl.runs.grid import defense_identity, run_grid
from mdrc_rl.runs.intervals import mean_interval
from mdrc_rl.runs.store import ResultStore, config_key
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.transforms.defense_factory import BLIND_QUIET, BLIND_WINDOW

RADIUS, STEPS = 0.5, 5
#: The default as it was when the rule was measured (before the tail test, docs/hardening.md "A test with no half to hide in").
DEFENSE = f"{DEFAULT_BEFORE_RANDOMIZED},quiet_tail=0.0"  # session 21's default, its records' keys
SEEDS = (0, 1, 2)
#: (city, controller, attack): the cells where the default is worse than no defense, and the ones a fallback risks.
CELLS = [(city, controller, attack) for city in ("jinan_1", "hangzhou_1") for controller in ("advanced_mplight", "advanced_max_pressure")
         for attack in ("none", "gaussian:scale=3.5", "minq:scale=4.0", "bias", "history_poison", "phase_aware")]  # fmt: skip
RESULTS, REPORT = "docs/results/reading_fallback.json", "docs/results/reading_fallback.md"


def _margin(policy, td, x, action):
    """The controller's value of ``action`` less its best other one, on ``x`` (…, N)."""
    probe = td.clone(False)
    probe.set(keys.OBSERVATION, x)
    values = policy(probe).get(keys.ACTION_VALUE)
    chosen = values.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    others = torch.nn.functional.one_hot(action, values.shape[-1]).bool() | ~torch.isfinite(values)
    return chosen - values.masked_fill(others, float("-inf")).amax(-1)


class ReadingFallback:
    """The controller behind the rule of the module docstring (it is called as the controller is)."""

    def __init__(self, policy) -> None:
        self.policy, self.in_keys, self.out_keys = policy, policy.in_keys, policy.out_keys
        self.kept, self.decisions = 0, 0
        self._state: dict = {}

    def __getattr__(self, name):
        return getattr(self.__dict__["policy"], name)

    def _smooth(self, td, reading) -> torch.Tensor:
        """(…, N): whether the readings' own change, pooled over the window, is under the quiet level."""
        valid = td.get(keys.VALID)
        now = float(td.get(keys.SIM_TIME).reshape(-1)[0])
        state = self._state
        if reading.dim() == 3 and state.get("time") != now:  # the env's decision (queries carry leading dims)
            if "reading" in state:
                state["previous"] = state["reading"]
                square = robust_noise_level(reading, state["previous"], valid) ** 2
                state["squares"] = ([*state.get("squares", []), square])[-BLIND_WINDOW:]
            state["reading"], state["time"] = reading.clone(), now
        if "previous" not in state:
            return torch.zeros(reading.shape[:-2], dtype=torch.bool)
        lead = reading.shape[:-3]
        flat = reading.reshape(-1, *reading.shape[-2:])
        previous = state["previous"].expand_as(reading).reshape(flat.shape)
        square = robust_noise_level(flat, previous, valid.expand(reading.shape[:-1]).reshape(flat.shape[:-1])).reshape(*lead, -1) ** 2
        kept = state["squares"][:-1]
        pooled = (square + sum(kept)) / (1 + len(kept))
        return pooled.sqrt() <= BLIND_QUIET

    def _plausible(self, td, recovered, action) -> torch.Tensor:
        x, found = recovered.detach().clone(), torch.zeros(action.shape, dtype=torch.bool)
        with torch.enable_grad():
            for step in range(STEPS + 1):
                x.requires_grad_(True)
                margin = _margin(self.policy, td, x, action)
                found |= (margin >= 0).detach()
                if step == STEPS:
                    break
                (grad,) = torch.autograd.grad(margin.sum(), x)
                x = torch.minimum(torch.maximum(x.detach() + RADIUS / 2 * grad.sign(), recovered - RADIUS), recovered + RADIUS)
        return found

    def __call__(self, td):
        reading = td.get(keys.OBSERVATION_RECEIVED, None)
        out = self.policy(td)
        if reading is None or reading.shape != td.get(keys.OBSERVATION).shape:
            return out
        on_reading = td.clone(False)
        on_reading.set(keys.OBSERVATION, reading)
        read = self.policy(on_reading)
        ambiguous = (read.get(keys.ACTION) != out.get(keys.ACTION)) & self._smooth(td, reading)
        if bool(ambiguous.any()):
            ambiguous &= self._plausible(td, td.get(keys.OBSERVATION), read.get(keys.ACTION))
        if reading.dim() == 3:
            self.decisions += int(ambiguous.numel())
            self.kept += int(ambiguous.sum())
        for key in (keys.ACTION, keys.ACTION_VALUE):
            mask = ambiguous if key == keys.ACTION else ambiguous.unsqueeze(-1)
            out.set(key, torch.where(mask, read.get(key), out.get(key)))
        return out


def _episode(city, controller, attack, seed) -> dict:
    wrapped = {}
    original = episode._controller

    def controller_with_rule(cfg, env):
        wrapped["policy"] = ReadingFallback(original(cfg, env))
        return wrapped["policy"]

    episode._controller = controller_with_rule
    try:
        result = episode.run_episode(city, controller, seed=seed, attack=None if attack == "none" else attack, defense=DEFENSE,
                                     progress=False)  # fmt: skip
    finally:
        episode._controller = original
    policy = wrapped["policy"]
    return {"att": result["att"], "kept": policy.kept / max(policy.decisions, 1)}


def _write_json(path, data) -> None:
    handle, tmp = tempfile.mkstemp(dir=os.path.dirname(path) or ".", suffix=".tmp")
    with os.fdopen(handle, "w") as out:
        json.dump(data, out, indent=1, sort_keys=True)
    os.replace(tmp, path)


def _stored(store, city, controller, attack, defense) -> list[dict]:
    attacks = [None if attack == "none" else option_from_spec("attack", attack)]
    defenses = {} if defense == "none" else {"defenses": [option_from_spec("defense", defense)]}
    return run_grid(store, [city], [controller], list(SEEDS), attacks=attacks, progress=False, run=False, **defenses)


def _key(city, controller, attack, seed) -> str:
    """A cell's key in the results file: the defense's fully resolved identity (every option, the model's sha256) and
    the rule's settings are hashed in, so a changed default or rule is run anew."""
    identity = {"defense": defense_identity(option_from_spec("defense", DEFENSE)), "radius": RADIUS, "steps": STEPS,
                "quiet": BLIND_QUIET, "window": BLIND_WINDOW}  # fmt: skip
    return f"{city}/{controller}/{attack}/{config_key(identity)[:16]}/seed{seed}"


def _cell(results, base: float) -> str:
    if len(results) != len(SEEDS):
        return "–"
    return f"{mean_interval([r['att'] for r in results])} ({statistics.fmean(r['att'] for r in results) / base:.3f}×)"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--render-only", action="store_true", help="write the page from what is stored")
    args = parser.parse_args(argv)
    results = {}
    if os.path.exists(RESULTS):
        with open(RESULTS) as handle:
            results = json.load(handle)
    if not args.render_only:
        for city, controller, attack in CELLS:
            for seed in SEEDS:
                key = _key(city, controller, attack, seed)
                if key not in results:
                    results[key] = _episode(city, controller, attack, seed)
                    _write_json(RESULTS, results)
                    print(key, results[key], flush=True)
    store = ResultStore("docs/results/store")
    rows = []
    for city, controller, attack in CELLS:
        got = [results.get(_key(city, controller, attack, s)) for s in SEEDS]
        none, default = (_stored(store, city, controller, attack, d) for d in ("none", DEFENSE))
        clean = _stored(store, city, controller, "none", "none")
        base = statistics.fmean(r["att"] for r in clean) if len(clean) == len(SEEDS) else float("nan")
        rule = "–" if None in got else f"{_cell(got, base)}, kept {100 * statistics.fmean(r['kept'] for r in got):.1f}%"
        rows.append([city, controller, attack, _cell(none, base), _cell(default, base), rule])
    lines = ["# Falling back to the reading where the evidence is ambiguous", "",
             "Made by: `python scripts/reading_fallback.py` (the rule and why it is not a library option: its docstring and",
             "docs/hardening.md, \"Falling back to the reading\"). **default**: `defense=mdrc` as it was before the tail test",
             "(`mdrc:model=jinan_2,eta=0.0,quiet_tail=0.0`); **+ fallback**: the same with the",
             "controller's decision on what arrived kept where it differs from its decision on the recovery, the readings' own",
             f"change is under the quiet level ({BLIND_QUIET}, pooled over {BLIND_WINDOW} decisions) and a state within {RADIUS} of the",
             "recovered one (per element) makes the controller choose it. **kept**: the share of intersection-decisions where",
             "the reading's decision was kept. ATT (s, mean over seeds 0, 1, 2 [95% Student t interval]) and / the controller's clean undefended ATT.",
             f"Machine: {platform.machine()}, Python {platform.python_version()}.", "",
             *markdown_table(["city", "controller", "attack", "undefended", "default", "+ fallback"], rows), ""]  # fmt: skip
    with open(REPORT, "w") as handle:
        handle.write("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
