# @package _global_
# `mdrc controllers-report`: every shipped learned controller, greedy, beside these references
# (docs/results/controllers.md).
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
reference: [fixed_time, advanced_max_pressure]
