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
#: Most diffusion steps T a denoiser is trained with; a step count or start step beyond it names no step.
MAX_DIFFUSION_STEPS = 1000
#: Most samples a recovery draws per decision (``ensemble``, RePaint's ``resamples``, RobustLight's ``repeats``).
MAX_SAMPLES = 1000
#: Largest attack scale (sensor units): far beyond what any lane holds (a 1 km lane holds 201 vehicles), and
#: small enough that squared errors of float32 readings stay finite (1e30 made an episode's MSE inf).
MAX_ATTACK_SCALE = 1e6
