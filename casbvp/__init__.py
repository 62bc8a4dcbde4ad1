"""casbvp: boundary value problems of nonlinear vibrating systems.

Models (CasADi), mixed-time conditions ``A·y(a) + B·y(b) = C``, multiple shooting solved by a
globalized Newton method or IPOPT, and solutions checked by casbvp's own recomputed residuals.
"""

from .bc import LinearBC, NonlinearBC
from .multipoint import MultipointBC
from .comparison import compare
from .errors import CasbvpError, ExpressionError, InputError, NotFoundError, ProblemFileError, SolveError
from .fit import FitResult, FitStatus, fit
from .io import bundled_problems, load, load_system
from .models import Model, chain, duffing, rayleigh, van_der_pol
from .continuation import continuation
from .control import (ControlProblem, ControlSolution, LQRBaseline, lqr_comparison, optimal_control, passive_design,
                      smallest_bound)
from .periodic import PeriodicSolution, hopf_orbit, periodic
from .problem import BVP
from .solution import Solution, Status
from .solvers import METHODS, simulate, solve
from .stability import Equilibrium, equilibrium, floquet_multipliers
from .sweep import plot_map, sweep, sweep_summary

__version__ = "0.1.0"

__all__ = [
    "BVP",
    "CasbvpError",
    "ControlProblem",
    "ControlSolution",
    "Equilibrium",
    "ExpressionError",
    "FitResult",
    "FitStatus",
    "InputError",
    "LQRBaseline",
    "LinearBC",
    "MultipointBC",
    "METHODS",
    "Model",
    "NonlinearBC",
    "NotFoundError",
    "PeriodicSolution",
    "ProblemFileError",
    "Solution",
    "SolveError",
    "Status",
    "bundled_problems",
    "chain",
    "compare",
    "continuation",
    "duffing",
    "equilibrium",
    "fit",
    "floquet_multipliers",
    "hopf_orbit",
    "load",
    "load_system",
    "lqr_comparison",
    "optimal_control",
    "passive_design",
    "periodic",
    "plot_map",
    "rayleigh",
    "simulate",
    "smallest_bound",
    "solve",
    "sweep",
    "sweep_summary",
    "van_der_pol",
]
