# @package _global_
# `mdrc meta-data-report`: what a meta-model learns from (one light episode per source, or a
# buffer that reaches jams) and how it scales (shared over the sources, or per city rescaled
# from the target's few-shot samples). docs/results/meta_data.md.
held_out:
  hangzhou:
    target: hangzhou_1
    sources: [jinan_1, cologne8]
  jinan:
    target: jinan_1
    sources: [hangzhou_1, cologne8]
methods: [pooled, reptile]
# The wide buffers (docs/results/buffers.md): one episode each, into runs/buffers_cov/<city>.
wide_episodes:
  - {controller: fixed_time, seed: 0}
  - {controller: advanced_max_pressure, epsilon: 0.1, seed: 1}
  - {controller: advanced_max_pressure, attack: "gaussian:scale=3.5", seed: 2}
  - {controller: advanced_max_pressure, seed: 0}
fidelity_attacks:
  - "gaussian:scale=3.5"
  - "uniform:scale=3.5"
  - mask_50
recorded_by: [advanced_max_pressure, fixed_time]
attacks:
  - "gaussian:scale=3.5"
  - mask_50
controllers: [advanced_max_pressure]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
# The report's models are committed beside its records (as meta.yaml's): retraining is not bit-reproducible
# across machines and every record is keyed by its model's sha256.
model_store: docs/results/models
