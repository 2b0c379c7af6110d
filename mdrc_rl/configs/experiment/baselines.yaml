# @package _global_
# `mdrc baselines`: the rule-based controllers on all eight scenarios (docs/results/baselines.md).
scenarios: [jinan_1, jinan_2, jinan_3, hangzhou_1, hangzhou_2, newyork_1, newyork_2, cologne8]
controllers: [fixed_time, max_pressure, advanced_max_pressure]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
# 196 intersections, minutes per episode: one seed.
large: [newyork_1, newyork_2]
seeds_large: [0]
