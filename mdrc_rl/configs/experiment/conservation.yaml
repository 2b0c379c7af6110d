# @package _global_
# `mdrc blind-report experiment=conservation report=docs/results/conservation_closed_loop.md`: the hardened
# blind defense of docs/hardening.md with and without the conservation anchor (the loops at both ends of
# every road, docs/sensing.md "Road flows"), against failures seen through imperfect detectors and the
# adaptive attacks, each run against the defense of its column.
title: "Vehicle conservation as an anchor: the hardened blind defense with and without it"
experiment_name: conservation
intro:
  - "**hardened**: `mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0` (docs/hardening.md)."
  - "**+ conservation 2**: the same with `conservation=2.0`: the env counts the vehicles crossing both ends of"
  - "every road; an approach reading 0 everywhere while its loops say at least 3 vehicles have been on it for"
  - "60 s is taken as failed and inpainted, and each approach's recovered vehicles are cut to the loops' count"
  - "plus 2 (a projection onto a convex set that holds the truth). Roads whose upstream end is not a controlled"
  - "intersection have no entry loop and are left alone (jinan_1: 14 of 48 approaches, hangzhou_1: 16 of 64)."
  - "Every attack has an l-inf budget of 4.0 and is run against the defense of its column (PGD differentiates"
  - "through it, straight-through at both boxes). The attacks perturb the lane sensors only; the loops are"
  - "untouched (what tampering with them costs is in docs/results/conservation.md)."
scenarios: [jinan_1, hangzhou_1]
controllers: [advanced_mplight, advanced_max_pressure]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
attacks:
  - mask_50
  - "gaussian:scale=3.5"
  - pgd
  - bias
  - phase_aware
  - history_poison
  - history_lookahead
defenses:
  hardened: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0"
  hardened + conservation 2: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,conservation=2.0"
detector_attacks:
  - {name: sensor_failure, directions: [W, E], detector: {recall: 0.8, precision: 1.0}}
  - {name: sensor_failure, directions: [W, E], detector: {recall: 0.6, precision: 1.0}}
detector_defenses:
  hardened: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0"
  hardened + conservation 2: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,conservation=2.0"
fixed_level_defense: ""
calibration_controller: ""
residual_recordings: []
# Sparse white-box PGD: at most 8 of an intersection's 24 elements changed per decision, so the blind noise
# estimate (a median of the changes) stays near the clean level: an attack aimed at the estimate's threshold.
# Its undefended and hardened cells are read from the store (scripts/conservation_refs.py runs them).
few_cells:
  - label: "hardened + conservation 2"
    defense: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,conservation=2.0"
    attacks: ["pgd:sparse=8"]
    against: hardened
    scenarios: [jinan_1]
    seeds: [0, 1]  # sparse PGD through the hardened defense takes 3-8 min an episode here (the top-k projection every step)
  # The loops themselves attacked: every stop-bar loop with loops at both ends of its road counts 2 vehicles too
  # many per decision. No check trips (a junction's balance has no upper check), and the anchor falls to 0, so
  # the box cuts true vehicles: an attack that does nothing to a defense that does not read the loops.
  - label: "hardened + conservation 2"
    defense: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,conservation=2.0"
    attacks: [loop_tamper]
    against: hardened
    scenarios: [jinan_1]
oracle_label: hardened
blind_label: hardened + conservation 2
blind_verdicts: false  # both columns are blind: the recall-0.8 rows are read against the perfect-detector row instead
ratio_targets:
  pgd: 1.5
  bias: 1.15
  phase_aware: 1.15
  history_poison: 1.15
  history_lookahead: 1.15
targets_figure: conservation_targets.png
