# @package _global_
# `mdrc rq-index`: the paper's research questions, each mapped to the reports that answer it, with a headline
# table rerun at five seeds (docs/results/README.md). The headline cells are those of defenses.yaml and meta.yaml
# (the same configs, so seeds 0-2 are their published records and seeds 3-4 were added for this index); the
# models are those studies' (their experiments' settings, from their model store).
seeds: [0, 1, 2, 3, 4]
controller: advanced_max_pressure
# RQ1 and RQ2: per city, the defenses of defenses.yaml named here; {target}: the city's target-trained model.
defended:
  RQ1:
    cities: [jinan_1, hangzhou_1]
    attacks: ["gaussian:scale=3.5", "uniform:scale=3.5", "minq:scale=4.0"]
  RQ2:
    cities: [jinan_1, hangzhou_1]
    attacks: [mask_25, mask_50]
defended_columns:
  undefended: none
  paper MDRC (oracle): mdrc_paper
  default MDRC (blind): mdrc  # today's default since session 29; until then the default until session 24,
  # "mdrc:model=jinan_2,eta=0.0,phase_test=0.0,offset_test=0.0,phase_level=pooled,conservation_spread=false" (its records stay)
  RobustLight (oracle): "robustlight:model={target}"
# RQ3: held-out networks of meta.yaml; {<model>}: that study's model of the held-out city.
transfer:
  held_out: [hangzhou, cologne8]
  attacks: ["gaussian:scale=3.5", "uniform:scale=3.5", "minq:scale=4.0", mask_50]
transfer_columns:
  undefended: none
  single-source (oracle): "mdrc_paper:model={single-source}"
  reptile (oracle): "mdrc_paper:model={reptile}"
  reptile (blind): "mdrc_paper:model={reptile},noise_std=estimate"
  target (oracle): "mdrc_paper:model={target}"
  few-shot 100 from reptile (oracle): "mdrc_paper:model={few-shot 100 from reptile}"
# Paired-by-seed comparisons (a, b) of each RQ's table: a - b per seed, its 95% t interval.
comparisons:
  RQ1:
    - [default MDRC (blind), undefended]
    - [paper MDRC (oracle), RobustLight (oracle)]
    - [default MDRC (blind), paper MDRC (oracle)]
  RQ2:
    - [default MDRC (blind), undefended]
    - [paper MDRC (oracle), RobustLight (oracle)]
    - [default MDRC (blind), paper MDRC (oracle)]
  RQ3:
    - [reptile (oracle), undefended]
    - [reptile (oracle), single-source (oracle)]
    - [few-shot 100 from reptile (oracle), reptile (oracle)]
    - [reptile (blind), reptile (oracle)]
