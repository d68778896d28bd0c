"""The identified electrical power model of the G1 left arm (paper eq:power).

Pure numpy; imports neither torch nor FastAPI.
"""

from power.model import (
    TERM_NAMES,
    EnergyBreakdown,
    PowerModel,
    PowerParams,
    PowerParamsError,
    PowerTerms,
    default_params_path,
    load_power_params,
)

__all__ = [
    "TERM_NAMES",
    "EnergyBreakdown",
    "PowerModel",
    "PowerParams",
    "PowerParamsError",
    "PowerTerms",
    "default_params_path",
    "load_power_params",
]
