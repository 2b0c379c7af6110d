# @package _global_
# `mdrc recovery-report`: recovery fidelity on a replayed clean episode, and closed-loop ATT
# with MDRC in front, oracle and blind (docs/results/recovery.md). Defenses are options of the defense group.
scenarios: [jinan_1, hangzhou_1]
controllers: [advanced_max_pressure, advanced_mplight]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
attacks:
  - "gaussian:scale=3.5"
  - "gaussian:scale=4.0"
  - "uniform:scale=3.5"
  - "uniform:scale=4.0"
  - mask_25
  - mask_50
# Closed loop only: they query a live controller (the last two query MDRC + controller).
closed_loop_attacks:
  - "mad:scale=3.5"
  - "mad:scale=4.0"
  - "minq:scale=3.5"
  - "minq:scale=4.0"
  - "mad:scale=4.0,knows_defense=true"
  - "minq:scale=4.0,knows_defense=true"
defenses:
  corrupted input: none
  last value held: last_value
  Kalman: kalman
  MDRC oracle: mdrc_paper
  MDRC blind: "mdrc_paper:noise_std=estimate"
# Run in closed loop as given (the oracle) and, being MDRC, blind beside it (noise_std=estimate).
closed_loop_defense: mdrc_paper
