# @package _global_
# `mdrc meta-report`: leave one network out (docs/results/meta.md). Each held-out target is
# a network none of its sources shares; jinan_1/2/3 are one network, hangzhou_1/2 another.
# NewYork (196 intersections) is left out of the sources: one pass over its windows costs
# 17x a JiNan pass, and it does not fit this machine's time for the study.
held_out:
  hangzhou:
    target: hangzhou_1
    sources: [jinan_1, cologne8]
  jinan:
    target: jinan_1
    sources: [hangzhou_1, cologne8]
  cologne8:
    target: cologne8
    sources: [jinan_1, hangzhou_1]
  grid4x4:
    target: ${sumo_rl:nets/RESCO/grid4x4/grid4x4.sumocfg}
    sources: [jinan_1, hangzhou_1, cologne8]
    # No controller was trained on grid4x4: the learned one runs zero-shot (any_city.md).
    controllers: [advanced_max_pressure, "advanced_mplight:transfer_from=hangzhou_1"]
fidelity_attacks:
  - "gaussian:scale=3.5"
  - "uniform:scale=3.5"
  - mask_50
attacks:
  - "gaussian:scale=3.5"
  - "uniform:scale=3.5"
  - "minq:scale=4.0"
  - mask_50
# The learned controller is the one shipped for each target (trained there); MDRC is what transfers.
controllers: [advanced_max_pressure, advanced_mplight]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
closed_loop_models: [single-source, reptile, pooled, target, few-shot 100 from reptile, few-shot 100 from pooled]
shots: [50, 100]
# The study's models are committed beside its records: retraining is not bit-reproducible across machines
# (float kernels differ), and every closed-loop record is keyed by its model's sha256, so models kept in the
# untracked runs/store were lost with the machine and their records could no longer be found.
model_store: docs/results/models
