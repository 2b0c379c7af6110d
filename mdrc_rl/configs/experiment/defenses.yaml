# @package _global_
# `mdrc defenses-report`: MDRC against the defenses it is compared with (docs/results/defenses.md).
# {target}: the city's model trained on its own clean episode of data_seed (100, never an evaluation
# seed); {meta}: its Reptile model from other networks (the meta study's); the *_T / *_mu entries are
# the same trainings with one setting changed (the diffusion-step and meta-step sweeps).
cities: [jinan_1, hangzhou_1]
attacks:
  - "gaussian:scale=3.5"
  - "gaussian:scale=4.0"
  - "uniform:scale=3.5"
  - "uniform:scale=4.0"
  - "minq:scale=4.0"
  - mask_25
  - mask_50
defenses:
  none: none
  mdrc paper: mdrc_paper
  mdrc blind: "mdrc_paper:noise_std=estimate"
  mdrc reptile: "mdrc_paper:model={meta}"
  mdrc reptile, DDPM: "mdrc_ddpm:model={meta}"
  ddim_target: "ddim_target:model={target}"
  robustlight: "robustlight:model={target}"
  dmbp: "dmbp:model={target}"
  kalman: kalman
  hold: hold
  interp: interp
  zero_fill: zero_fill
  ddim_target T=50: "ddim_target:model={target_T50}"
  ddim_target T=150: "ddim_target:model={target_T150}"
  mdrc reptile T=50: "mdrc_paper:model={meta_T50}"
  mdrc reptile T=150: "mdrc_paper:model={meta_T150}"
  mdrc reptile mu=0.01: "mdrc_paper:model={meta_mu001}"
  mdrc reptile mu=0.5: "mdrc_paper:model={meta_mu05}"
target_variants:
  target_T50: {diffusion_steps: 50}
  target_T150: {diffusion_steps: 150}
meta_variants:
  meta_T50: {diffusion_steps: 50}
  meta_T150: {diffusion_steps: 150}
  meta_mu001: {meta_step: 0.01}
  meta_mu05: {meta_step: 0.5}
# Jinan's and HangZhou's Reptile models are the meta study's (meta.yaml): sources of other networks.
meta_sources:
  jinan_1: [hangzhou_1, cologne8]
  hangzhou_1: [jinan_1, cologne8]
# The deployable default (defense=mdrc: blind, trust radius, empty start, conservation, stop-bar silence) reads
# the road loops, which the fidelity replay does not record: closed loop only.
# `mdrc default` is defense=mdrc as it is today (session 28's: the phase and offset tests, the phase test's second
# recovery at its own level, the box spread to the border); `default before randomization` the default until
# session 24. Each spec names what it keeps, so its records keep their keys (session 25's default, this page's column
# until session 29, is "mdrc:phase_test=0.0,offset_test=0.0,phase_level=pooled,conservation_spread=false": its records
# stay in the store).
closed_loop_only:
  mdrc default: mdrc
  default before randomization: "mdrc:model=jinan_2,eta=0.0,phase_test=0.0,offset_test=0.0,phase_level=pooled,conservation_spread=false"
closed_loop: [none, mdrc paper, mdrc blind, mdrc default, default before randomization, robustlight, dmbp, kalman]
controllers: [advanced_max_pressure, advanced_colight]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
# The report's models are committed beside its records (as meta.yaml's): retraining is not bit-reproducible
# across machines and every record is keyed by its model's sha256.
model_store: docs/results/models
