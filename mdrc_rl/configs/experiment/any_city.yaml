# @package _global_
# `mdrc any-city-report`: cities given only by their SUMO files (docs/results/any_city.md).
# Two RESCO networks of the installed sumo-rl: a regular 4x4 grid and 7 irregular signals of
# Ingolstadt (T-junctions, shared lanes, missing approaches).
cities:
  - ${sumo_rl:nets/RESCO/grid4x4/grid4x4.sumocfg}
  - ${sumo_rl:nets/RESCO/ingolstadt7/ingolstadt7.sumocfg}
controllers:
  - fixed_time
  - max_pressure
  - advanced_max_pressure
  - advanced_mplight:transfer_from=hangzhou_1
  - advanced_mplight:transfer_from=jinan_1
  - advanced_colight:transfer_from=hangzhou_1
attack_controllers:
  - advanced_max_pressure
  - advanced_mplight:transfer_from=hangzhou_1
attacks:
  - "gaussian:scale=3.5"
  - "uniform:scale=3.5"
  - "mad:scale=3.5"
  - "minq:scale=3.5"
  - mask_50
defense: mdrc_paper
seeds: [0, 1, 2]  # the seeds of the published page; without this line a study runs DEFAULT_SEEDS, 0-4 (runs/intervals.py)
# ingolstadt7's seeds spread widely (one gridlock moves a mean by 50%): its attacked cells on ten seeds,
# with blind - oracle seed by seed, to tell a real difference from chance.
seed_check:
  city: ${sumo_rl:nets/RESCO/ingolstadt7/ingolstadt7.sumocfg}
  seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  attacks: [none, "gaussian:scale=3.5", "minq:scale=3.5"]
