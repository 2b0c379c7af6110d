"""Shared fixtures. SUMO tests open one libsumo simulation at a time and always close it."""

from __future__ import annotations

import pytest

from mdrc_rl.envs import active_simulation


@pytest.fixture(autouse=True)
def _no_leaked_simulation():
    """A test that leaves a simulation open would break every later SUMO test."""
    yield
    sim = active_simulation()
    if sim is not None:
        sim.close()
        pytest.fail("a test left a libsumo simulation open; close the env in the test")


@pytest.fixture(scope="session")
def grid2x2():
    """The synthetic 2x2 scenario, built once into the user's cache."""
    from mdrc_rl.scenarios import build_scenario

    return build_scenario("grid2x2")
