"""Signal controllers as TensorDictModules: :func:`make_controller` builds them by name.

Examples:
    >>> sorted(CONTROLLERS)
    ['advanced_colight', 'advanced_max_pressure', 'advanced_mplight', 'fixed_time', 'max_pressure']
"""

from mdrc_rl.controllers.colight import CoLightQNet
from mdrc_rl.controllers.factory import CONTROLLERS, RULE_BASED, make_controller, required_features
from mdrc_rl.controllers.learned import LEARNED, load_controller
from mdrc_rl.controllers.mplight import FRAPQNet
from mdrc_rl.controllers.rule_based import AdvancedMaxPressure, FixedTime, MaxPressure

__all__ = [
    "CONTROLLERS",
    "LEARNED",
    "RULE_BASED",
    "CoLightQNet",
    "FRAPQNet",
    "load_controller",
    "AdvancedMaxPressure",
    "FixedTime",
    "MaxPressure",
    "make_controller",
    "required_features",
]
