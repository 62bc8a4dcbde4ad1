"""casbvp: boundary value problems of nonlinear vibrating systems.

Models (CasADi), mixed-time conditions ``A·y(a) + B·y(b) = C``, multiple shooting solved by a
globalized Newton method or IPOPT, and solutions checked by casbvp's own recomputed residuals.
"""

from .bc import LinearBC, NonlinearBC
from .comparison import compare
from .errors import CasbvpError, ExpressionError, InputError, ProblemFileError, SolveError
from .io import bundled_problems, load
from .models import Model, chain, duffing, rayleigh, van_der_pol
from .periodic import PeriodicSolution, periodic
from .problem import BVP
from .solution import Solution, Status
from .solvers import METHODS, simulate, solve
from .stability import Equilibrium, equilibrium, floquet_multipliers

__version__ = "0.1.0"

__all__ = [
    "BVP",
    "CasbvpError",
    "Equilibrium",
    "ExpressionError",
    "InputError",
    "LinearBC",
    "METHODS",
    "Model",
    "NonlinearBC",
    "PeriodicSolution",
    "ProblemFileError",
    "Solution",
    "SolveError",
    "Status",
    "bundled_problems",
    "chain",
    "compare",
    "duffing",
    "equilibrium",
    "floquet_multipliers",
    "load",
    "periodic",
    "rayleigh",
    "simulate",
    "solve",
    "van_der_pol",
]
