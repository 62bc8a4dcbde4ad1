"""Exception hierarchy: every error casbvp raises derives from `CasbvpError`."""

from __future__ import annotations


class CasbvpError(Exception):
    """Root of casbvp's exceptions."""


class InputError(CasbvpError, ValueError):
    """Bad input: a message that names the argument and says expected vs actual."""


class ExpressionError(InputError):
    """A string expression from a problem file could not be parsed safely."""


class ProblemFileError(InputError):
    """A problem file is malformed (not TOML, missing section, wrong type, ...)."""


class SolveError(CasbvpError):
    """A solve did not succeed; ``solution`` is the failed Solution (last iterate kept)."""

    def __init__(self, solution):
        self.solution = solution
        super().__init__(f"{solution.status.name}: {solution.message}")


class NotFoundError(CasbvpError):
    """A numerical search found nothing (no equilibrium from the guess, no settled oscillation):
    not bad input, an outcome -- the message says what was tried."""
