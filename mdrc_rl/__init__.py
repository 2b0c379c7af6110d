"""mdrc_rl: resilient traffic-signal control on SUMO with TorchRL.

Entry points: :func:`make_env` (a :class:`~mdrc_rl.envs.TrafficSignalEnv` for a named
scenario) and :func:`mdrc_rl.controllers.make_controller`.
"""

from __future__ import annotations

__version__ = "0.1.0"


def make_env(scenario: str, seed: int = 0, **cfg):
    """The signal-control env of a registered scenario.

    Args:
        scenario: A name from ``mdrc scenarios`` (e.g. ``"jinan_1"``).
        seed: SUMO's seed for the first episode.
        **cfg: Keyword arguments of :class:`~mdrc_rl.envs.TrafficSignalEnv`.

    Examples:
        >>> make_env("atlantis")
        Traceback (most recent call last):
        ...
        ValueError: unknown scenario 'atlantis'; ...
    """
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.scenarios import get_scenario

    get_scenario(scenario)  # unknown names fail before SUMO starts
    return TrafficSignalEnv(scenario, seed=seed, **cfg)


__all__ = ["make_env", "__version__"]
