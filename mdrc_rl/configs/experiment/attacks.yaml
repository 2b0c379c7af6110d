# @package _global_
# `mdrc attacks-report`: controllers under every attack with no defense, the paper's "base"
# column (docs/results/attacks.md). An attack is an option of the attack group with changes.
scenarios: [jinan_1, hangzhou_1]
controllers: [advanced_max_pressure, advanced_mplight, advanced_colight, fixed_time]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
attacks:
  - "gaussian:scale=3.5"
  - "gaussian:scale=4.0"
  - "uniform:scale=3.5"
  - "uniform:scale=4.0"
  - "mad:scale=3.5"
  - "mad:scale=4.0"
  - "minq:scale=3.5"
  - "minq:scale=4.0"
  - mask_25
  - mask_50
  - kriging
  - random_missing
