"""The paper's studies and the demos: each report one module (and one experiment YAML).

A leaf: nothing in the library imports a study; ``mdrc`` finds them by name
(:mod:`mdrc_rl.studies.registry`).
"""
