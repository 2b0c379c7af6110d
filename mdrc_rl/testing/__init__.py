"""Small pure-torch stand-ins for tests and docstring examples (no SUMO)."""

from mdrc_rl.testing.mock_env import MockSignalEnv

__all__ = ["MockSignalEnv"]
