# `mdrc simulate` / `mdrc compare`: closed-loop episodes of a controller, optionally attacked.
# Any value can be overridden on the command line, e.g. `env.episode_seconds=600`.
defaults:
  - scenario: jinan_1
  - controller: advanced_max_pressure
  # Between sensors and controller: none, gaussian, uniform, mad, minq, mask_25, mask_50,
  # kriging, random_missing (configs/attack/); e.g. `attack=mad attack.scale=4.0`.
  - attack: none
  - _self_

seed: 0
progress: true
# Write the metrics as JSON here (null: print only).
out: null

env:
  # Per-channel sensor features (pressure, running, queue, count, raw_pressure,
  # outgoing_queue); the controller's own features are added when missing.
  features: [pressure, running]
  n_phases: 4
  decision_interval: 15
  yellow: 5
  # null: the scenario's episode length (3600 s).
  episode_seconds: null
  reward: queue
  reward_scale: 0.25
  # SUMO's jam teleport threshold in s; -1 disables teleports.
  time_to_teleport: 300
