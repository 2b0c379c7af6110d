"""Limits every layer checks against, in one place (imports nothing).

Examples:
    >>> MAX_SEED == 2**31 - 1, MAX_EPISODE_SECONDS // 3600
    (True, 168)
"""

#: Longest episode accepted, in simulated seconds (a week); the env refuses longer ones too.
MAX_EPISODE_SECONDS = 7 * 24 * 3600
#: SUMO's ``--seed`` is a signed 32-bit integer.
MAX_SEED = 2**31 - 1
