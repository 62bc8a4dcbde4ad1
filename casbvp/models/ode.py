"""The generic model: named states, named parameters, optional inputs and a CasADi right-hand side."""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from ..errors import InputError
from .expr import non_ascii, parse_expression

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\[[0-9]+\])?$")


class Symbols:
    """Read access to a vector of CasADi symbols by name or by position (``y["x"]``, ``y[0]``)."""

    def __init__(self, names: Sequence[str], vector: ca.SX):
        self._names = list(names)
        self._index = {name: i for i, name in enumerate(self._names)}
        self._vector = vector

    def __getitem__(self, key):
        if isinstance(key, str):
            if key not in self._index:
                raise KeyError(f"unknown name {key!r}; expected one of {self._names}")
            return self._vector[self._index[key]]
        return self._vector[key]

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            return self[name]
        except KeyError as err:
            raise AttributeError(str(err)) from None

    def __len__(self):
        return len(self._names)

    def __iter__(self):
        return (self._vector[i] for i in range(len(self._names)))

    @property
    def vector(self) -> ca.SX:
        return self._vector


def _check_names(kind: str, names: Sequence[str]) -> list[str]:
    names = list(names)
    for name in names:
        odd = non_ascii(name) if isinstance(name, str) else None
        if odd:
            raise InputError(f"{kind} name {name!r} has {odd}; names must be ASCII identifiers")
        if not isinstance(name, str) or not _NAME.match(name):
            raise InputError(f"{kind} name {name!r} is not a valid name (letters, digits, '_', optional [i])")
    seen = set()
    for name in names:
        if name in seen:
            raise InputError(f"{kind} name {name!r} is given twice")
        seen.add(name)
    return names


class Model:
    """A first-order ODE ``dy/dt = f(t, y, p, u)`` with named states, parameters and inputs.

    Parameters
    ----------
    states : sequence of str
        State names in order, e.g. ``["x1", "v1", "x2", "v2"]``.
    rhs : callable or mapping
        Either a Python function ``rhs(t, y, p, u)`` (or ``rhs(t, y, p)``) returning one CasADi
        expression per state (``y``, ``p`` and ``u`` are indexable by name and by position), or a
        mapping from each state name to a string expression, parsed safely.
    params : mapping, optional
        Parameter names and default values.
    inputs : sequence of str, optional
        Names of input signals (held at given values during a solve; zero by default).
    name : str
        Short name used in titles and file names.
    pairs : sequence of (str, str), optional
        (position, velocity) state pairs, one per degree of freedom, for x-t and phase plots.
    aliases : mapping, optional
        Extra names accepted for states (e.g. ``y1`` for ``x1``).
    units : mapping, optional
        Units of states, parameters and inputs for axis labels (e.g. ``{"x1": "m", "v1": "m/s",
        "k[1]": "N/m"}``); names without one are labelled bare.
    """

    def __init__(
        self,
        states: Sequence[str],
        rhs: Callable | Mapping[str, str],
        params: Mapping[str, float] | None = None,
        inputs: Sequence[str] | None = None,
        *,
        name: str = "ode",
        pairs: Sequence[tuple[str, str]] | None = None,
        aliases: Mapping[str, str] | None = None,
        units: Mapping[str, str] | None = None,
        positive: Sequence[str] = (),
    ):
        self.name = str(name)
        self.states = tuple(_check_names("state", states))
        if not self.states:
            raise InputError("a model needs at least one state")
        # Positions by name: a chain of 10 000 masses looks its 20 000 names up one by one.
        self._state_positions = {s: i for i, s in enumerate(self.states)}
        params = dict(params or {})
        self.param_names = tuple(_check_names("parameter", params))
        self.defaults = {}
        for key, value in params.items():
            self.defaults[key] = _finite_float(value, f"parameter {key!r}")
        self.inputs = tuple(_check_names("input", inputs or ()))
        clash = set(self.states) & (set(self.param_names) | set(self.inputs) | {"t"})
        clash |= set(self.param_names) & (set(self.inputs) | {"t"})
        if clash:
            raise InputError(f"names used twice among states, parameters, inputs and t: {sorted(clash)}")

        self.t = ca.SX.sym("t")
        self.y = ca.SX.sym("y", len(self.states))
        self.p = ca.SX.sym("p", len(self.param_names))
        self.u = ca.SX.sym("u", len(self.inputs))
        self.f = self._build_rhs(rhs)
        # The text of each equation when the model came from expressions: error messages quote it.
        self.equations = {s: str(rhs[s]) for s in self.states} if isinstance(rhs, Mapping) else {}

        self.pairs = tuple((str(x), str(v)) for x, v in (pairs or ()))
        for x, v in self.pairs:
            for state in (x, v):
                if state not in self._state_positions:
                    raise InputError(f"pair state {state!r} is not a state of the model {list(self.states)}")
        self.aliases = dict(aliases or {})
        self.units = dict(units or {})
        self.positive = tuple(positive)
        self._positive = frozenset(self.positive)
        for key in self.positive:
            if key not in self.defaults:
                raise InputError(f"positive parameter {key!r} is not a parameter of the model")
            self._check_positive(key, self.defaults[key])
        # One CasADi Function for the right-hand side, reused by every integrator and solver.
        self.rhs_function = ca.Function(
            f"{self.name}_rhs", [self.t, self.y, self.p, self.u], [self.f], ["t", "y", "p", "u"], ["dydt"]
        )
        self._jac_y = ca.Function("jac_y", [self.t, self.y, self.p, self.u], [ca.jacobian(self.f, self.y)])

    # -- construction -------------------------------------------------------------------------
    def _build_rhs(self, rhs) -> ca.SX:
        n = len(self.states)
        if isinstance(rhs, Mapping):
            missing = [s for s in self.states if s not in rhs]
            extra = [k for k in rhs if k not in self._state_positions]
            if missing:
                raise InputError(f"rhs has no expression for state(s) {missing}")
            if extra:
                raise InputError(f"rhs gives expressions for unknown state(s) {extra}; states are {list(self.states)}")
            symbols = {"t": self.t}
            symbols.update({s: self.y[i] for i, s in enumerate(self.states)})
            symbols.update({s: self.p[i] for i, s in enumerate(self.param_names)})
            symbols.update({s: self.u[i] for i, s in enumerate(self.inputs)})
            parts = [parse_expression(rhs[s], symbols, where=f"model.rhs.{s}") for s in self.states]
        elif callable(rhs):
            y = Symbols(self.states, self.y)
            p = Symbols(self.param_names, self.p)
            u = Symbols(self.inputs, self.u)
            out = rhs(self.t, y, p, u) if _takes_inputs(rhs) else rhs(self.t, y, p)
            if isinstance(out, ca.SX) and out.shape == (n, 1):
                parts = None  # already the column of right-hand sides (the chain's, built whole)
            else:
                parts = list(out) if not isinstance(out, (ca.SX, ca.MX, ca.DM)) else [out[i] for i in range(out.numel())]
        else:
            raise InputError(f"rhs must be a callable or a mapping of state -> expression, got {type(rhs).__name__}")
        if parts is None:
            expr = out
        else:
            if len(parts) != n:
                raise InputError(f"rhs returned {len(parts)} expression(s); the model has {n} states")
            expr = ca.vertcat(*[ca.SX(part) if not isinstance(part, ca.SX) else part for part in parts])
        if expr.shape != (n, 1):
            raise InputError(f"rhs must give {n} scalar expressions, got shape {expr.shape}")
        # CasADi lists the symbols a Function's inputs do not provide in one pass over the graph;
        # testing every symbol against every input with depends_on was quadratic in the states.
        probe = ca.Function("rhs_free", [self.t, self.y, self.p, self.u], [expr], {"allow_free": True})
        free = [str(s) for s in probe.free_sx()] if probe.has_free() else []
        if free:
            raise InputError(f"rhs uses symbols that are not states, parameters, inputs or t: {free}")
        return expr

    # -- names ----------------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return len(self.states)

    def state_index(self, name: str) -> int:
        """Position of a state given by its name or an alias; error listing the valid names."""
        key = self.aliases.get(name, name)
        if key in self._state_positions:
            return self._state_positions[key]
        valid = list(self.states) + [a for a in self.aliases]
        raise InputError(f"unknown state {name!r}; expected one of: {', '.join(valid)}")

    def param_values(self, overrides: Mapping[str, float] | None = None) -> np.ndarray:
        """Parameter vector in model order: defaults updated by ``overrides`` (validated)."""
        values = dict(self.defaults)
        for key, value in (overrides or {}).items():
            if key not in values:
                raise InputError(
                    f"unknown parameter {key!r}; expected one of: {', '.join(self.param_names) or '(none)'}"
                )
            values[key] = _finite_float(value, f"parameter {key!r}")
            self._check_positive(key, values[key])
        return np.array([values[k] for k in self.param_names], dtype=float)

    def input_values(self, inputs: Mapping[str, float] | None = None) -> np.ndarray:
        """Input vector in model order: zeros updated by ``inputs`` (validated)."""
        u = np.zeros(len(self.inputs))
        for name, value in (inputs or {}).items():
            if name not in self.inputs:
                raise InputError(f"unknown input {name!r}; expected one of: {', '.join(self.inputs) or '(none)'}")
            u[self.inputs.index(name)] = _finite_float(value, f"input {name!r}")
        return u

    def _check_positive(self, key: str, value: float) -> None:
        if key in getattr(self, "_positive", ()) and not value > 0:
            raise InputError(f"parameter {key!r} must be positive, got {value}")

    def state_label(self, name: str) -> str:
        """``name (unit)`` for a state, parameter or input whose unit the model knows, else ``name``."""
        unit = self.units.get(name)
        return f"{name} ({unit})" if unit else name

    # -- numerics -------------------------------------------------------------------------------
    def affine_in_states(self, p, u=None) -> bool:
        """Whether ``f`` is affine in ``y`` at these parameter and input values (its Jacobian does
        not depend on the states once they are substituted: a cubic spring with k3 = 0 is linear)."""
        u = np.zeros(len(self.inputs)) if u is None else u
        y = ca.SX.sym("y", self.n_states)
        f = self.rhs_function(self.t, y, np.asarray(p, dtype=float), np.asarray(u, dtype=float))
        return not ca.depends_on(ca.jacobian(f, y), y)

    def jacobian(self, t: float, y, p, u=None) -> np.ndarray:
        """Jacobian ``df/dy`` at a point, as a dense array."""
        u = np.zeros(len(self.inputs)) if u is None else u
        return np.array(self._jac_y(t, y, p, u))

    def nonfinite_jacobian(self, t: float, y, p, u=None) -> dict[str, list[str]]:
        """Each equation whose row of ``df/dy`` is not finite at (t, y), with the states in which."""
        jac = self.jacobian(t, y, p, u)
        return {state: [self.states[j] for j in np.flatnonzero(~np.isfinite(row))]
                for state, row in zip(self.states, jac) if not np.all(np.isfinite(row))}

    def fastest_rate(self, t: float, y, p, u=None) -> tuple[float, float]:
        """(max |eigenvalue|, max real part) of the linearization at (t, y): sets step and segments."""
        jac = self.jacobian(t, y, p, u)
        if not np.all(np.isfinite(jac)):
            return math.inf, math.inf
        eig = np.linalg.eigvals(jac)
        return float(np.max(np.abs(eig))), float(np.max(eig.real))

    def __repr__(self):
        return f"Model({self.name!r}, states={list(self.states)}, params={self.defaults})"


def with_unused_parameters(model: Model, parameters: dict, suffix: str) -> Model:
    """``model`` with more parameters (names and defaults) that its right-hand side does not read:
    unknowns or values of a shooting system that only its conditions use.  Built once per model
    and suffix (kept on the model)."""
    key = f"_unused_parameters_{suffix}"
    cached = model.__dict__.get(key)
    if cached is not None:
        return cached
    n_p = len(model.param_names)

    def rhs(t, y, p, u):
        return model.rhs_function(t, y.vector, p.vector[:n_p], u.vector)

    extended = Model(model.states, rhs, {**model.defaults, **parameters}, model.inputs, name=f"{model.name}_{suffix}",
                     pairs=model.pairs, aliases=model.aliases, units=model.units, positive=model.positive)
    model.__dict__[key] = extended
    return extended


def _takes_inputs(function) -> bool:
    """Whether a callable rhs takes (t, y, p, u) rather than (t, y, p); decided once, so an error
    raised inside user code is never mistaken for the wrong signature."""
    import inspect

    try:
        parameters = list(inspect.signature(function).parameters.values())
    except (TypeError, ValueError):
        return True
    if any(p.kind is inspect.Parameter.VAR_POSITIONAL for p in parameters):
        return True
    positional = [p for p in parameters if p.kind in (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    return len(positional) >= 4


def _finite_float(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{what} must be a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise InputError(f"{what} must be finite, got {value}")
    return value
