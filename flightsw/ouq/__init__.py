"""flightsw.ouq: Optimal Uncertainty Quantification of the self-power condition (Section V, Eq. 21-23).

Library: :class:`OUQProblem`, :class:`Input`, :func:`solve` (U, L, extremal scenarios,
certification, the epsilon = 0 sup), :func:`certified_speed_m_s` / :func:`inverse_solve`
(inverse questions), the response registry :data:`RESPONSES`.  Onboard:
:class:`MarginMonitor` / :class:`MonitorParams`.
"""
from flightsw.ouq.bounds import (BoundResult, InverseResult, OUQResult, Scenario, certified_speed_m_s,
                                 inverse_solve, lower_bound, pnon_sup, solve, upper_bound)
from flightsw.ouq.monitor import MarginMonitor, MonitorParams
from flightsw.ouq.problems import (Input, InverseSpec, OUQProblem, ProblemError, load_problem,
                                   problem_from_dict)
from flightsw.ouq.responses import RESPONSES, Response, response_from_callable

__all__ = [
    "BoundResult", "InverseResult", "OUQResult", "Scenario", "certified_speed_m_s", "inverse_solve",
    "lower_bound", "pnon_sup", "solve", "upper_bound", "MarginMonitor", "MonitorParams", "Input",
    "InverseSpec", "OUQProblem", "ProblemError", "load_problem", "problem_from_dict", "RESPONSES",
    "Response", "response_from_callable",
]
