# @package _global_
# `mdrc blind-report experiment=reach report=docs/results/reach.md`: does a schedule that reaches the
# attack levels help? The shipped jinan_2 model (paper schedule, T = 100) reaches noise of std 2.69
# sensor units, so every attack at 3.5 or 4.0 starts at T, capped. `jinan_2_T150` is the same model
# trained with T = 150 (same data, seed and settings: `mdrc train-recovery --scenario jinan_2
# diffusion_steps=150`), whose schedule reaches 6.7: no cell here is capped.
title: "A schedule that reaches the attack levels: T = 100 (capped) against T = 150"
experiment_name: reach
intro:
  - "The shipped model's schedule (the paper's, T = 100) reaches noise of std 2.69 sensor units at step T, so"
  - "Gaussian noise, MinQ and PGD at 3.5 and 4.0 all start at T, capped. `jinan_2_T150` continues the same"
  - "schedule to T = 150 (reach 6.7 sensor units) and is trained on the same data with the same settings"
  - "(`mdrc train-recovery --scenario jinan_2 diffusion_steps=150`, shipped as"
  - "`mdrc_rl/diffusion/checkpoints/mdrc__jinan_2_T150.pt`). Oracle and blind, each with either model."
scenarios: [jinan_1, hangzhou_1]
controllers: [advanced_mplight, advanced_max_pressure]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
attacks:
  - "gaussian:scale=3.5"
  - "gaussian:scale=4.0"
  - "minq:scale=4.0"
defenses:
  MDRC oracle: mdrc_paper
  MDRC blind: "mdrc_paper:noise_std=estimate"
  MDRC T150 oracle: "mdrc_paper:model=jinan_2_T150"
  MDRC T150 blind: "mdrc_paper:model=jinan_2_T150,noise_std=estimate"
detector_attacks: []
detector_defenses: {}
fixed_level_defense: ""
calibration_controller: ""
# White-box PGD through each model, jinan_1 only (its cost); the T = 100 columns are adaptive.md's records.
few_cells:
  - label: "MDRC T150 oracle under PGD"
    defense: "mdrc_paper:model=jinan_2_T150"
    attacks: [pgd]
    against: MDRC oracle
    scenarios: [jinan_1]
  - label: "MDRC T150 blind under PGD"
    defense: "mdrc_paper:model=jinan_2_T150,noise_std=estimate"
    attacks: [pgd]
    against: MDRC blind
    scenarios: [jinan_1]
