# @package _global_
# `mdrc blind-report`: MDRC without the attack's noise level or a perfect fault detector,
# beside the oracle rows of the same cells (docs/results/blind.md).
scenarios: [jinan_1, hangzhou_1]
controllers: [advanced_max_pressure, advanced_mplight]
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
attacks:
  - "gaussian:scale=3.5"
  - "uniform:scale=3.5"
  - "minq:scale=4.0"
  - mask_50
defenses:
  MDRC oracle: mdrc_paper
  MDRC blind: "mdrc_paper:noise_std=estimate"
  MDRC blind, observation bound: "mdrc_paper:noise_std=estimate,bound=observation"
# The 50% mask seen through imperfect fault detectors, blind MDRC.
detector_attacks:
  - {name: sensor_failure, directions: [W, E], detector: {recall: 0.6, precision: 1.0}}
  - {name: sensor_failure, directions: [W, E], detector: {recall: 0.8, precision: 1.0}}
  - {name: sensor_failure, directions: [W, E], detector: {recall: 0.9, precision: 1.0}}
  - {name: sensor_failure, directions: [W, E], detector: {recall: 1.0, precision: 0.8}}
detector_defenses:
  MDRC blind: "mdrc_paper:noise_std=estimate"
# On clean runs only: what a fixed, attack-sized level costs when no attack is on.
fixed_level_defense: "mdrc_paper:noise_std=3.5"
oracle_label: MDRC oracle
blind_label: MDRC blind
calibration_controller: advanced_max_pressure
# Fidelity on a congested replay (FixedTime jams): does the bound cut them?
jam_recorded_by: fixed_time
jam_attacks: [none, "gaussian:scale=3.5", "uniform:scale=3.5"]
# A consistency check for failures the detector missed, beside plain blind MDRC.
check_defense: "mdrc_paper:noise_std=estimate,stuck_zero=2.0"
check_attacks:
  - none
  - "gaussian:scale=3.5"
  - {name: sensor_failure, directions: [W, E], detector: {recall: 0.6, precision: 1.0}}
  - {name: sensor_failure, directions: [W, E], detector: {recall: 0.8, precision: 1.0}}
