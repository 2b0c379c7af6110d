"""Benchmark scenarios: registry, CityFlow-to-SUMO converter and vendored data.

Examples:
    >>> from mdrc_rl.scenarios import get_scenario, list_scenarios
    >>> len(list_scenarios())
    10
    >>> get_scenario("hangzhou_1").n_intersections
    16
"""

from mdrc_rl.scenarios.build import build_scenario
from mdrc_rl.scenarios.built import BuiltScenario
from mdrc_rl.scenarios.files import is_scenario_file, scenario_from_files
from mdrc_rl.scenarios.load import load_scenario
from mdrc_rl.scenarios.registry import (
    ScenarioInfo,
    format_scenario_table,
    get_scenario,
    list_scenarios,
)

__all__ = [
    "BuiltScenario",
    "ScenarioInfo",
    "build_scenario",
    "format_scenario_table",
    "get_scenario",
    "is_scenario_file",
    "list_scenarios",
    "load_scenario",
    "scenario_from_files",
]
