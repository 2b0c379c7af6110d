"""Signal controllers as TensorDictModules: :func:`make_controller` builds them by name.

Examples:
    >>> sorted(CONTROLLERS)
    ['advanced_max_pressure', 'fixed_time', 'max_pressure']
"""

from mdrc_rl.controllers.factory import CONTROLLERS, make_controller, required_features
from mdrc_rl.controllers.rule_based import AdvancedMaxPressure, FixedTime, MaxPressure

__all__ = [
    "CONTROLLERS",
    "AdvancedMaxPressure",
    "FixedTime",
    "MaxPressure",
    "make_controller",
    "required_features",
]
