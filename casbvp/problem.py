"""The boundary value problem: model + interval + conditions + unknown parameters."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import casadi as ca
import numpy as np

from ._numeric_call import NumericCall
from .bc import LinearBC, NonlinearBC
from .errors import InputError
from .models.ode import Model, _finite_float


class BVP:
    """A two-point boundary value problem, frozen and validated on construction.

    Parameters
    ----------
    model : Model
        The ODE ``dy/dt = f(t, y, p, u)``.
    interval : (float, float)
        ``(a, b)`` with ``a < b``, in seconds.
    bc : LinearBC or NonlinearBC
        ``A·y(a) + B·y(b) = C`` or ``g(ya, yb, p) = 0``; ``n_states + len(unknowns)`` rows.
    params : mapping, optional
        Overrides of the model's parameter defaults.
    unknowns : mapping, optional
        Parameters to solve for, with a first guess each (one extra condition each).
    inputs : mapping, optional
        Constant values of the model's inputs (zero by default).
    title : str, optional
        Human-readable description.
    solver_options : mapping, optional
        Default keyword arguments of :func:`casbvp.solve` (from a problem file's ``[solver]``).
    """

    __slots__ = ("model", "a", "b", "bc", "params", "unknowns", "inputs", "title", "solver_options",
                 "source", "_p", "_u", "_unknown_index", "_bc_function", "_bc_scale", "_bc_derivatives",
                 "_bc_numeric", "_start_eigenvalues", "_affine")

    def __new__(cls, model=None, interval=None, bc=None, **options):
        from .multipoint import MultipointBC, MultipointBVP

        # Conditions at interior times make a multipoint problem, solved as its pieces stacked;
        # conditions at a and b only stay an ordinary BVP (converted in __init__).
        if cls is BVP and isinstance(bc, MultipointBC) and isinstance(model, Model):
            try:
                a, b = interval
                times, _ = bc.resolved(model, _finite_float(a, "interval start `a`"), _finite_float(b, "interval end `b`"))
            except (TypeError, ValueError) as err:
                if isinstance(err, InputError):
                    raise
                raise InputError(f"`interval` must be a pair (a, b), got {interval!r}") from None
            if len(times) > 2:
                return MultipointBVP(model, interval, bc, **options)
        return super().__new__(cls)

    def __init__(self, model: Model, interval, bc, *, params: Mapping[str, float] | None = None,
                 unknowns: Mapping[str, float] | None = None, inputs: Mapping[str, float] | None = None,
                 title: str | None = None, solver_options: Mapping | None = None, source: str | None = None):
        if not isinstance(model, Model):
            raise InputError(f"`model` must be a casbvp Model, got {type(model).__name__}")
        try:
            a, b = interval
        except (TypeError, ValueError):
            raise InputError(f"`interval` must be a pair (a, b), got {interval!r}") from None
        a = _finite_float(a, "interval start `a`")
        b = _finite_float(b, "interval end `b`")
        if not a < b:
            raise InputError(f"interval must have a < b, got a = {a}, b = {b}")
        from .multipoint import MultipointBC

        if isinstance(bc, MultipointBC):
            bc = bc.two_point(model, a, b)
        if not isinstance(bc, (LinearBC, NonlinearBC)):
            raise InputError(f"`bc` must be a LinearBC, NonlinearBC or MultipointBC, got {type(bc).__name__}")
        bc.check_states(model.n_states)

        p = model.param_values(params)
        unknowns = dict(unknowns or {})
        index = []
        for name, guess in unknowns.items():
            if name not in model.param_names:
                raise InputError(f"unknown parameter {name!r} to solve for; expected one of: {', '.join(model.param_names)}")
            if params and name in params:
                raise InputError(f"{name!r} is given both as a parameter value and as an unknown; give it once")
            p[model.param_names.index(name)] = _finite_float(guess, f"first guess of unknown {name!r}")
            model._check_positive(name, p[model.param_names.index(name)])
            index.append(model.param_names.index(name))

        u = model.input_values(inputs)

        ya = ca.SX.sym("ya", model.n_states)
        yb = ca.SX.sym("yb", model.n_states)
        g = bc.residual(ya, yb, model.p, (model.states, model.param_names))
        expected_rows = model.n_states + len(unknowns)
        if g.numel() != expected_rows:
            what = f"{model.n_states} states" + (f" + {len(unknowns)} unknown parameter(s)" if unknowns else "")
            raise InputError(f"the conditions must have {expected_rows} rows ({what}), got {g.numel()}")

        set_ = object.__setattr__
        set_(self, "model", model)
        set_(self, "a", a)
        set_(self, "b", b)
        set_(self, "bc", bc)
        set_(self, "params", MappingProxyType(dict(zip(model.param_names, p.tolist()))))
        set_(self, "unknowns", MappingProxyType(unknowns))
        set_(self, "inputs", MappingProxyType(dict(zip(model.inputs, u.tolist()))))
        set_(self, "title", title or f"{model.name} on [{a:g}, {b:g}]")
        set_(self, "solver_options", MappingProxyType(dict(solver_options or {})))
        set_(self, "source", source)
        p.setflags(write=False)
        u.setflags(write=False)
        set_(self, "_p", p)
        set_(self, "_u", u)
        set_(self, "_unknown_index", tuple(index))
        set_(self, "_bc_function", ca.Function("bc", [ya, yb, model.p], [g], ["ya", "yb", "p"], ["g"]))
        scale = bc.scale() if isinstance(bc, LinearBC) else bc.scale(expected_rows)
        set_(self, "_bc_scale", scale)

    def at_values(self, values: Mapping[str, float]) -> "BVP":
        """The same problem with other values of some fixed parameters.  Its CasADi functions take
        the parameters as inputs, so they are shared, not built again (a continuation renews the
        values in its conditions at every point)."""
        p = self._p.copy()
        for name, value in values.items():
            if name in self.unknowns or name not in self.params:
                raise InputError(f"`{name}` is not a fixed parameter of this problem (its fixed parameters: "
                                 f"{', '.join(k for k in self.params if k not in self.unknowns)})")
            p[self.model.param_names.index(name)] = float(value)
        p.setflags(write=False)
        copy = object.__new__(type(self))
        for slot in self.__slots__:
            if slot not in ("_start_eigenvalues", "_affine") and hasattr(self, slot):
                object.__setattr__(copy, slot, getattr(self, slot))
        object.__setattr__(copy, "_p", p)
        object.__setattr__(copy, "params", MappingProxyType(dict(zip(self.model.param_names, p.tolist()))))
        return copy

    def bc_derivatives(self) -> ca.Function:
        """``(ya, yb, p) -> (g, dg/dya, dg/dyb, dg/dp_unknown)``, built once per BVP."""
        try:
            return self._bc_derivatives
        except AttributeError:
            pass
        n, n_p = self.n_states, len(self.model.param_names)
        ya, yb, p = ca.SX.sym("ya", n), ca.SX.sym("yb", n), ca.SX.sym("p", n_p)
        g = self._bc_function(ya, yb, p)
        index = list(self._unknown_index)
        dg_dp = ca.jacobian(g, p)[:, index] if index else ca.SX(g.numel(), 0)
        function = ca.Function("bc_jac", [ya, yb, p], [g, ca.jacobian(g, ya), ca.jacobian(g, yb), dg_dp])
        object.__setattr__(self, "_bc_derivatives", function)
        return function

    def bc_numeric(self):
        """:meth:`bc_derivatives` evaluated on numpy arrays without CasADi's per-call conversions
        (the conditions are evaluated at every Newton iterate and line-search trial)."""
        try:
            return self._bc_numeric
        except AttributeError:
            pass
        call = NumericCall(self.bc_derivatives())
        object.__setattr__(self, "_bc_numeric", call)
        return call

    @property
    def affine(self) -> bool:
        """Whether the conditions are linear, no parameter is unknown and the model is affine in the
        states at the given values: then the discrete shooting equations are affine too, and one
        full Newton step solves them."""
        try:
            return self._affine
        except AttributeError:
            pass
        value = bool(isinstance(self.bc, LinearBC) and not self._unknown_index
                     and self.model.affine_in_states(self._p, self._u))
        object.__setattr__(self, "_affine", value)
        return value

    def __setattr__(self, name, value):
        raise AttributeError("BVP is frozen; build a new one (see BVP.replace)")

    def replace(self, **changes) -> "BVP":
        """A copy with some fields changed (``params`` are merged into the current ones)."""
        return replaced(self, changes)

    @property
    def interval(self) -> tuple[float, float]:
        return (self.a, self.b)

    @property
    def n_states(self) -> int:
        return self.model.n_states

    @property
    def n_unknowns(self) -> int:
        return len(self._unknown_index)

    @property
    def param_vector(self) -> np.ndarray:
        """All parameter values in model order (unknowns at their first guesses)."""
        return self._p

    @property
    def input_vector(self) -> np.ndarray:
        return self._u

    def start_eigenvalues(self) -> tuple[complex, ...] | None:
        """The eigenvalues of the linearization at y = 0, t = a (None where it is not finite)."""
        try:
            return self._start_eigenvalues  # the BVP is frozen: computed once
        except AttributeError:
            pass
        jacobian = self.model.jacobian(self.a, np.zeros(self.n_states), self._p, self._u)
        eigenvalues = tuple(map(complex, np.linalg.eigvals(jacobian))) if np.all(np.isfinite(jacobian)) else None
        object.__setattr__(self, "_start_eigenvalues", eigenvalues)
        return eigenvalues

    def horizon_rates(self) -> tuple[float, float]:
        """(fastest |eigenvalue|, largest growth rate) of the linearization at y = 0, t = a."""
        eigenvalues = self.start_eigenvalues()
        if eigenvalues is None:
            raise InputError(self._nonfinite_jacobian_message())
        return max(map(abs, eigenvalues)), max(lam.real for lam in eigenvalues)

    def _nonfinite_jacobian_message(self) -> str:
        """Which equation of which file, and the part of it that is likely singular at 0."""
        from .models.expr import singular_at_zero

        model = self.model
        rows = model.nonfinite_jacobian(self.a, np.zeros(self.n_states), self._p, self._u)
        state, columns = next(iter(rows.items()))
        text = model.equations.get(state)
        where = f"in {self.source}, " if self.source else ""
        equation = f"the equation of {state}" + (f" (`{text}`)" if text else "")
        message = (f"{where}{equation}: its Jacobian at y = 0 is not finite "
                   f"(d/d{', d/d'.join(columns)}{'; also in ' + ', '.join(list(rows)[1:]) if len(rows) > 1 else ''})")
        suspects = singular_at_zero(text, model.states) if text else []
        if suspects:
            message += "; likely cause: " + ", ".join(f"`{part}` ({why})" for part, why in suspects)
        else:
            message += " (a power with a negative or fractional exponent, a sqrt, log or division of a state at 0?)"
        return message + "; fix the expression, or if it is meant, give `step` and `segments` explicitly"

    def __repr__(self):
        return f"BVP({self.title!r}, interval=({self.a}, {self.b}), bc={self.bc!r}, unknowns={dict(self.unknowns)})"


def replaced(problem, changes: dict):
    """``problem`` (a BVP or a multipoint problem) with some fields changed, built anew through BVP:
    ``params`` are merged into the current values; an unknown's value is its first guess, not a
    parameter value (unless given as one now)."""
    fields = dict(model=problem.model, interval=(problem.a, problem.b), bc=problem.bc, params=dict(problem.params),
                  unknowns=dict(problem.unknowns), inputs=dict(problem.inputs), title=problem.title,
                  solver_options=dict(problem.solver_options), source=problem.source)
    changes = dict(changes)
    given = dict(changes.pop("params", {}) or {})
    fields.update(changes)
    fields["params"] = {k: v for k, v in fields["params"].items() if k not in fields["unknowns"]}
    fields["params"].update(given)
    return BVP(fields.pop("model"), fields.pop("interval"), fields.pop("bc"), **fields)
