"""Symbolic right-hand sides: no intervals, no solvers."""

from .chain import chain
from .ode import Model
from .oscillators import duffing, rayleigh, van_der_pol

__all__ = ["Model", "chain", "duffing", "rayleigh", "van_der_pol"]
