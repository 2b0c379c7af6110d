"""Limits every layer checks against, in one place (imports nothing).

Examples:
    >>> MAX_SEED == 2**31 - 1, MAX_EPISODE_SECONDS // 3600
    (True, 168)
    >>> MAX_DIFFUSION_STEPS, MAX_ATTACK_SCALE
    (1000, 1000000.0)
"""

#: Longest episode accepted, in simulated seconds (a week); the env refuses longer ones too.
MAX_EPISODE_SECONDS = 7 * 24 * 3600
#: SUMO's ``--seed`` is a signed 32-bit integer.
MAX_SEED = 2**31 - 1
#: Most vehicles one city's demand may plan to depart within one episode (vehicles, trips and
#: flows, a random flow by its expected count): far above any bundled city's (a few
#: thousand an hour) and small enough for the plan to fit in memory (a row is ~0.3 KB).
MAX_DEPARTURES_PER_EPISODE = 1_000_000
#: Most diffusion steps T a denoiser is trained with; a step count or start step beyond it names no step.
MAX_DIFFUSION_STEPS = 1000
#: Most samples a recovery draws per decision (``ensemble``, RePaint's ``resamples``, RobustLight's ``repeats``).
MAX_SAMPLES = 1000
#: Largest attack scale (sensor units: vehicles): far beyond any lane's count (a 1 km lane holds
#: 201 vehicles), and small enough that squared errors of float32 readings stay finite (1e30
#: overflowed them to inf).
MAX_ATTACK_SCALE = 1e6
