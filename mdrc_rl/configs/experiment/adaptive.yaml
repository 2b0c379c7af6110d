# @package _global_
# `mdrc blind-report experiment=adaptive report=docs/results/adaptive.md`: attacks that know the
# defense (white-box PGD through MDRC + controller, bias, phase-aware patterns, history
# poisoning), undefended and with MDRC oracle / blind, against issue 12's targets.
title: "Adaptive attacks: an attacker who knows the defense"
experiment_name: adaptive
intro:
  - "Every attack here has an l-inf budget of 4.0 sensor units on existing channels (docs/adaptive_attacks.md);"
  - "white-box PGD (20 steps) differentiates through the sanity check, MDRC (straight-through at its clamps) and"
  - "the controller. MDRC oracle is told noise std 4.0 (the budget); MDRC blind estimates it. MDRC here is not"
  - "hardened: this is the baseline docs/results/hardening.md (the hardened defense, same attacks) starts from."
  - "Why the targets missed below are missed, and what was tried against each: docs/hardening.md (\"Why the"
  - "remaining targets are missed\"); the hardened defense's own distance to each target: hardening.md."
  - "The table \"the default (defense=mdrc)\" is the deployable default run against itself, with EOT over 4 of its"
  - "draws where the attack follows a gradient (its undefended cell is the row without EOT); its cells are those of"
  - "docs/results/default_defense.md, which has every row on three networks."
scenarios: [jinan_1, hangzhou_1]
controllers: [advanced_mplight, advanced_max_pressure]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
attacks:
  - pgd
  - bias
  - phase_aware
  - history_poison
  - history_lookahead
defenses:
  MDRC oracle: mdrc_paper
  MDRC blind: "mdrc_paper:noise_std=estimate"
detector_attacks: []
detector_defenses: {}
fixed_level_defense: ""
calibration_controller: ""
few_cells:
  # The deployable default (defense=mdrc: blind, trust radius 4, empty start, the road loops' box, silence check and
  # floor, the tail test, randomized on the T = 150 model, the phase and offset tests at their own level, the box
  # spread to the border), its cells those of
  # docs/results/default_defense.md
  # (scripts/default_defense.py): every attack that follows a gradient averages it over 4 of its draws (EOT 4).
  - label: "the default (defense=mdrc)"
    defense: mdrc
    attacks: [none, "pgd:eot=4", bias, phase_aware, history_poison, "history_lookahead:eot=4", "evade:method=hold",
              "evade:method=query", "evade:eot=4"]
    against: "MDRC blind"
ratio_targets:
  pgd: 1.5
  bias: 1.15
  phase_aware: 1.15
  history_poison: 1.15
  history_lookahead: 1.15
