# @package _global_
# `mdrc blind-report experiment=evasion report=docs/results/evasion_closed_loop.md`: attacks that read the
# defense's settings and keep its own detectors quiet (attack=evade, docs/adaptive_attacks.md "Attacks on the
# detectors"), against the hardened blind defense of docs/hardening.md, with and without the conservation
# anchor, and against "all of it" on a few cells. Each attack is cut to the envelope of the checks of the
# defense of its column; undefended, there is nothing to evade and it is the unconstrained attack.
title: "Attacks on the detectors: the defense's own thresholds walked along"
experiment_name: evasion
intro:
  - "Every attack here is `attack=evade`: it reads the settings of the defense it runs against and cuts each"
  - "proposal to what that defense's checks let through, using 0.9 of every threshold: the blind noise estimate"
  - "(the median change since the last recovered state, pooled over 4 decisions) at most 0.9 x the quiet"
  - "level 1.5, so the defense passes the reading on; within the trust radius and the sanity bounds; each"
  - "approach's counted vehicles within the loops' count + 0.9 x 2 (conservation); every channel within 0.9 x 3.0"
  - "of the attacker's own forecast of the defense's model (consistency, \"all of it\" only); no channel made to"
  - "read all zero. **hold**: the phase-aware hold pattern (+4 on the phase in force, -4 elsewhere) cut to that"
  - "envelope, no queries. **query**: 32 random vertices of the l-inf ball of 4.0 (sparse 8: 8 random elements"
  - "per intersection at full budget), each cut, the one that moves the defended controller's choice kept."
  - "**PGD**: 10 signed-gradient steps through the defense and the controller, every iterate cut."
  - "Undefended, the envelope is the l-inf ball: the same proposals uncut."
  - "**hardened**: `mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0` (docs/hardening.md)."
  - "**+ conservation 2**: the same with `conservation=2.0` (docs/hardening.md, \"The conservation anchor\")."
scenarios: [jinan_1, hangzhou_1]
controllers: [advanced_mplight, advanced_max_pressure]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
attacks:
  - "evade:method=hold"
  - "evade:method=query"
  - "evade:method=query,sparse=8"
  - evade
defenses:
  hardened: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0"
  hardened + conservation 2: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,conservation=2.0"
detector_attacks: []
detector_defenses: {}
fixed_level_defense: ""
calibration_controller: ""
residual_recordings: []
few_cells:
  # "All of it" (docs/hardening.md): its consistency check (RePaint of every channel, 3.0) and randomized sampler
  # (eta 1) are one more threshold for the envelope; PGD through it costs about 0.8 s a decision here.
  - label: "all of it"
    defense: "mdrc_paper:model=jinan_2_T150,noise_std=estimate,warm_start=empty,trust_radius=4.0,consistency=3.0,eta=1.0"
    attacks: ["evade:method=hold", "evade:method=query"]
    against: hardened
    scenarios: [jinan_1]
  - label: "all of it, PGD"
    defense: "mdrc_paper:model=jinan_2_T150,noise_std=estimate,warm_start=empty,trust_radius=4.0,consistency=3.0,eta=1.0"
    attacks: [evade]
    against: hardened
    scenarios: [jinan_1]
    seeds: [0]  # 0.8 s a decision through the consistency check's RePaint: one seed
  # No threshold at all: denoise every decision at the defended budget (the noise level a deployment designs for,
  # not the attack's), the trust box around the reading. The envelope is then the ball (and the sanity bounds).
  - label: "always on: fixed level 4.0 + trust 4"
    defense: "mdrc_paper:noise_std=4.0,trust_radius=4.0"
    attacks: ["evade:method=hold", "evade:method=query", evade]
    against: hardened
    scenarios: [jinan_1]
  # The deployable default (defense=mdrc): + conservation 2 with the stop-bar silence check (whose all-zero rule the
  # attack keeps to as it does the conservation's) and the conservation floor, which the attack keeps above; seed 0.
  # Until session 24's (the default before the randomized recovery on the T = 150 model: default_defense.md has today's).
  - label: "default before randomization"
    defense: "mdrc:model=jinan_2,eta=0.0,phase_test=0.0,offset_test=0.0,phase_level=pooled,conservation_spread=false"
    attacks: ["evade:method=hold", "evade:method=query", evade]
    against: hardened + conservation 2
    scenarios: [jinan_1, hangzhou_1]
    seeds: [0]
  # One check at a time: the hold pattern kept inside the quiet level only (the conservation box then cuts it),
  # or inside the conservation bound only (the blind estimate then sees it).
  - label: "+ conservation 2, one check evaded"
    defense: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,conservation=2.0"
    attacks: [{name: evade, method: hold, checks: [quiet]}, {name: evade, method: hold, checks: [conservation]}]
    scenarios: [jinan_1]
oracle_label: hardened
blind_label: hardened + conservation 2
blind_verdicts: false  # both columns are blind
ratio_targets:  # issue 26: every detector-threshold attack <= 1.5x clean; the hold pattern is the phase-aware one (<= 1.15x)
  "evade:method=hold": 1.15
  "evade:method=query": 1.5
  "evade:method=query,sparse=8": 1.5
  evade: 1.5
targets_figure: evasion_targets.png
