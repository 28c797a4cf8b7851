"""flightsw.estimation: the power-balance estimator (I_PV, P_g, P_c, P_non), Section IV.

See :mod:`flightsw.estimation.power_estimator` for the model and equations.
"""
from flightsw.estimation.params import EstimatorParams
from flightsw.estimation.power_estimator import STATE_NAMES, PowerEstimator

__all__ = ["EstimatorParams", "PowerEstimator", "STATE_NAMES"]
