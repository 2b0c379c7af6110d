# @package _global_
# `mdrc blind-report experiment=hardening report=docs/results/hardening.md`: MDRC hardened against the
# adaptive attacks of docs/results/adaptive.md, each attack run against the hardened defense itself
# (white-box PGD differentiates through it, the look-ahead poisoning queries it, the drift ramps in
# slowly so that no single decision shows the bias), beside the unhardened oracle and blind columns.
title: "Hardening MDRC against an attacker who knows the defense"
experiment_name: hardening
intro:
  - "Every attack has an l-inf budget of 4.0 sensor units (docs/adaptive_attacks.md) and is run against the"
  - "defense in its column: white-box PGD (20 steps) differentiates through that defense (straight-through at"
  - "every clamp, the trust radius included), the look-ahead poisoning queries it, and the drift is the answer"
  - "to the empty warm start (it ramps in over 8 decisions, so no decision shows the bias as a change)."
  - "**trust 4**: every recovered element within 4.0 of what a working sensor delivered (the budget defended"
  - "against: a design parameter of the deployment, not the attack's level; for any attack within it the truth"
  - "is in that box, so the projection never moves an element further from it than the model put it)."
  - "**empty start**: the history of the first decision is an empty network (every bundled scenario starts with no vehicle; a deployed"
  - "defense runs before any attack), so an attack from the first decision shows as a change instead of"
  - "becoming the history. The first tables compare them with the unhardened columns; the last ones are"
  - "options tried on a few cells only because of their cost. docs/hardening.md says what was chosen and why."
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
  MDRC oracle + trust 4: "mdrc_paper:trust_radius=4.0"
  MDRC blind + empty start + trust 4: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0"
detector_attacks: []
detector_defenses: {}
fixed_level_defense: ""
calibration_controller: ""
residual_recordings:
  - jinan_1__advanced_max_pressure
  - jinan_1__fixed_time
  - hangzhou_1__advanced_max_pressure
  - hangzhou_1__fixed_time
few_cells:
  - label: "blind hardened + consistency 3.0"
    defense: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,consistency=3.0"
    attacks: [none, bias]
    against: "MDRC blind + empty start + trust 4"
    scenarios: [jinan_1]
  - label: "blind hardened, randomized (eta 1)"
    defense: "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,eta=1.0"
    attacks: [none, pgd, "pgd:eot=4"]
    against: "MDRC blind + empty start + trust 4"
    scenarios: [jinan_1]
  # No estimate at all: always denoise at the defended budget. Under every attack here (all at 4.0) it is
  # the "MDRC oracle + trust 4" column by construction (the same noise level); on clean traffic it pays.
  - label: "always on: fixed level 4.0 + trust 4"
    defense: "mdrc_paper:noise_std=4.0,trust_radius=4.0"
    attacks: [none]
    against: "MDRC blind + empty start + trust 4"
    scenarios: [jinan_1]
  # Everything that helped on the cells above at once, against the strongest attack for each part: PGD with
  # EOT over 4 draws (the recovery is random; next item), a bias below the consistency threshold, the drift
  # and a drift five times slower (0.1 per decision: below any per-decision check).
  - label: "all of it: T150 + empty start + trust 4 + consistency 3.0 + randomized"
    defense: "mdrc_paper:model=jinan_2_T150,noise_std=estimate,warm_start=empty,trust_radius=4.0,consistency=3.0,eta=1.0"
    attacks: [none, bias, "bias:scale=2.5", phase_aware, "phase_aware:scale=2.5", history_poison,
              "history_poison:ramp_decisions=40", history_lookahead]
    against: "MDRC blind + empty start + trust 4"
    scenarios: [jinan_1]
  # The phase-aware pattern against "all of it": the trust box around a reading the attacker set keeps
  # the recovered error on the attack's side (+ on the served phase's lanes, - elsewhere). Dropping the
  # channels the consistency check rejects, and the whole intersection where half of it is rejected,
  # removes that; the pattern at 2.5 (under the check's threshold) is the attack that knows it.
  - label: "all of it, rejected channels dropped, whole intersection at half"
    defense: "mdrc_paper:model=jinan_2_T150,noise_std=estimate,warm_start=empty,trust_radius=4.0,consistency=3.0,eta=1.0,inconsistent=dropped,consistency_share=0.5"
    attacks: [none, phase_aware, "phase_aware:scale=2.5"]
    against: "MDRC blind + empty start + trust 4"
    scenarios: [jinan_1]
  # Channels the check rejects one by one stay boxed (what keeps "all of it" cheap on clean traffic); an
  # intersection three quarters rejected is taken as failed whole, with no box round its readings.
  - label: "all of it, an intersection three quarters rejected failed whole"
    defense: "mdrc_paper:model=jinan_2_T150,noise_std=estimate,warm_start=empty,trust_radius=4.0,consistency=3.0,eta=1.0,consistency_share=0.75"
    attacks: [none, phase_aware, "phase_aware:scale=2.5", bias, history_poison, history_lookahead]
    against: "MDRC blind + empty start + trust 4"
    scenarios: [jinan_1]
  # PGD with EOT over 4 draws through the consistency check's RePaint and the T = 150 sampler: one episode
  # takes about 280 s with this machine to itself (over 45 min when three other jobs share it).
  - label: "all of it, under white-box PGD with EOT 4"
    defense: "mdrc_paper:model=jinan_2_T150,noise_std=estimate,warm_start=empty,trust_radius=4.0,consistency=3.0,eta=1.0"
    attacks: ["pgd:eot=4"]
    against: "MDRC blind + empty start + trust 4"
    scenarios: [jinan_1]
  # The same defense on another network (the model's forecast is JiNan's), against the attacks above; PGD with
  # EOT 4 through it on seed 0 only, for cost.
  - label: "all of it on hangzhou_1 (another network)"
    defense: "mdrc_paper:model=jinan_2_T150,noise_std=estimate,warm_start=empty,trust_radius=4.0,consistency=3.0,eta=1.0"
    attacks: [none, bias, phase_aware, history_poison, history_lookahead]
    against: "MDRC blind + empty start + trust 4"
    scenarios: [hangzhou_1]
  - label: "all of it on hangzhou_1, under white-box PGD with EOT 4"
    defense: "mdrc_paper:model=jinan_2_T150,noise_std=estimate,warm_start=empty,trust_radius=4.0,consistency=3.0,eta=1.0"
    attacks: ["pgd:eot=4"]
    against: "MDRC blind + empty start + trust 4"
    scenarios: [hangzhou_1]
    seeds: [0]
  # The deployable default (defense=mdrc: blind, trust radius 4, empty start, the road loops' box, silence check and
  # floor, the tail test, randomized on the T = 150 model, the phase and offset tests at their own level, the box
  # spread to the border), its cells those of
  # docs/results/default_defense.md
  # (scripts/default_defense.py): every attack that follows a gradient averages it over 4 of its draws (EOT 4).
  - label: "the default (defense=mdrc)"
    defense: mdrc
    attacks: [none, "pgd:eot=4", bias, phase_aware, history_poison, "history_lookahead:eot=4", "evade:method=hold",
              "evade:method=query", "evade:eot=4"]
    against: "MDRC blind + empty start + trust 4"
ratio_targets:
  pgd: 1.5
  bias: 1.15
  phase_aware: 1.15
  history_poison: 1.15
  history_lookahead: 1.15
