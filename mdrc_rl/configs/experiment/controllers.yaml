# @package _global_
# `mdrc controllers-report`: every shipped learned controller, greedy, beside these references
# (docs/results/controllers.md).
seeds: [0, 1, 2]
reference: [fixed_time, advanced_max_pressure]
