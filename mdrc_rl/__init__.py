"""mdrc_rl: resilient traffic-signal control on SUMO with TorchRL.

Entry points: :func:`make_env` (a :class:`~mdrc_rl.envs.TrafficSignalEnv` for a bundled
scenario or a city's SUMO files) and :func:`mdrc_rl.controllers.make_controller`.
"""

from __future__ import annotations

from pathlib import Path

__version__ = "0.1.0"


def make_env(scenario, seed: int = 0, *, routes=(), begin=None, duration=None, **cfg):
    """The signal-control env of a bundled scenario or of a city given by its SUMO files.

    Args:
        scenario: A name from ``mdrc scenarios`` (e.g. ``"jinan_1"``), a ``.sumocfg`` path,
            or a ``.net.xml`` path together with ``routes``.
        seed: SUMO's seed for the first episode.
        routes: Demand files (routes, trips or flows) of a city given by files.
        begin: Simulation begin (s) of a city given by files; else its ``.sumocfg``'s.
        duration: Episode length (s) of a city given by files; else its ``.sumocfg``'s.
        **cfg: Keyword arguments of :class:`~mdrc_rl.envs.TrafficSignalEnv`.

    Examples:
        >>> make_env("atlantis")
        Traceback (most recent call last):
        ...
        ValueError: unknown scenario 'atlantis'; ...
    """
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.scenarios import load_scenario

    spec = {"name": scenario, "routes": list(routes), "begin": begin, "duration": duration}
    if not isinstance(scenario, (str, Path)):
        if routes or begin is not None or duration is not None:
            raise ValueError("routes, begin and duration apply to a city given by files")
        spec = scenario
    # Unknown names and missing files fail before SUMO starts.
    built = load_scenario(spec, cfg.pop("cache_dir", None), emergency_share=cfg.pop("emergency_share", None),
                          n_phases=cfg.get("n_phases", 4))  # fmt: skip
    return TrafficSignalEnv(built, seed=seed, **cfg)


__all__ = ["make_env", "__version__"]
