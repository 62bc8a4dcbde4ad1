"""The one-parameter families the engine follows: equilibria, BVP solutions, periodic orbits and
forced responses (each F(x) = 0 with λ last, its Jacobian, test functions and what a point reports).
"""

from __future__ import annotations

import math
import re

import casadi as ca
import numpy as np

from ..bc import LinearBC, NonlinearBC
from ..errors import InputError
from ..models.ode import Model
from ..problem import BVP
from ..periodic import (_conditions, _forced_verdict, _integral_conditions, integral_phase_model, period_name,
                        poincare_phase_model, reference_coefficients, refined_extremes, time_scaled,
                        trace_integral)
from ..solvers.accuracy import estimate, residual_error, state_scales
from ..solvers.shooting import segment_blocks, Transcription
from ..stability import (eigen_verdict, first_lyapunov_coefficient, floquet_multipliers, hopf_criticality,
                         liouville_checked, orbit_verdict)


# -- parameters -----------------------------------------------------------------------------------
HOMOTOPIES = ("homotopy:bc", "homotopy:nonlinear")
# Above this many states the Liouville check of each orbit on a branch (a tight integration of
# the trace of the Jacobian) costs more than the point itself and is left out.
LIOUVILLE_MAX_STATES = 20


def _param_index(model: Model, name: str) -> int:
    if name not in model.param_names:
        raise InputError(f"unknown parameter {name!r} to continue in; expected one of: "
                         f"{', '.join(model.param_names) or '(none)'}; for a BVP also " + ", ".join(HOMOTOPIES)
                         + " or a boundary value such as v1(b)")
    return model.param_names.index(name)


def homotopy_model(model: Model, kind: str) -> Model:
    """The model with one more parameter ``homotopy`` (s):

    * ``"bc"``: the same right-hand side (s only scales the conditions' values);
    * ``"nonlinear"``: ``f(0) + J₀·y + s·(f(y) - f(0) - J₀·y)`` with J₀ the Jacobian at y = 0 — the
      linear problem at s = 0, the model at s = 1 (for a chain: k3, c3 and gamma scaled by s).
    """
    if kind == "bc":
        return spare_parameter(model, "homotopy", "bc_homotopy")
    key = f"_homotopy_{kind}"
    cached = model.__dict__.get(key)
    if cached is not None:
        return cached
    name = _unused_name(model, "homotopy")
    n_p = len(model.param_names)
    zero = ca.DM.zeros(model.n_states)

    def rhs(t, y, p, u):
        s = p[name]
        base = p.vector[:n_p]
        f = model.rhs_function(t, y.vector, base, u.vector)
        f0 = model.rhs_function(t, zero, base, u.vector)
        J0 = ca.substitute(ca.jacobian(model.rhs_function(t, y.vector, base, u.vector), y.vector), y.vector, zero)
        linear = f0 + ca.mtimes(J0, y.vector)
        return linear + s * (f - linear)

    wrapped = Model(model.states, rhs, {**model.defaults, name: 1.0}, model.inputs, name=f"{model.name}_{kind}_homotopy",
                    pairs=model.pairs, aliases=model.aliases, units=model.units, positive=model.positive)
    model.__dict__[key] = wrapped
    return wrapped


def _unused_name(model: Model, name: str) -> str:
    while name in model.param_names or name in model.states or name in model.inputs:
        name += "_"
    return name


def spare_parameter(model: Model, name: str, suffix: str) -> Model:
    """The model with one more parameter (``name``, or ``name_`` … if taken, the last of
    ``param_names``) that its right-hand side does not use: an unknown of the shooting system
    that only the conditions read (a boundary value's λ, a Neimark-Sacker curve's κ)."""
    from ..models.ode import with_unused_parameters

    return with_unused_parameters(model, {_unused_name(model, name): 1.0}, suffix)


# -- families ---------------------------------------------------------------------------------------
class EquilibriumFamily:
    """x = (y, λ), F = f(t0, y, p(λ), u)."""

    kind = "equilibrium"

    def __init__(self, model: Model, param: str, params=None, inputs=None):
        self.model = model
        self.name = param
        self.k = _param_index(model, param)
        self.p = model.param_values(params)
        self.u = model.input_values(inputs)
        y, p = model.y, model.p
        f = model.rhs_function(0.0, y, p, ca.DM(self.u))
        self._F = ca.Function("equilibrium_family", [y, p], [f, ca.jacobian(f, y), ca.jacobian(f, p)[:, self.k]])

    def _p(self, lam):
        p = self.p.copy()
        p[self.k] = lam
        return p

    def residual(self, x):
        return np.array(self._F(x[:-1], self._p(x[-1]))[0]).reshape(-1)

    def jacobian(self, x):
        from scipy.sparse import csc_matrix

        f, jy, jp = self._F(x[:-1], self._p(x[-1]))
        return np.array(f).reshape(-1), csc_matrix(np.hstack([np.array(jy), np.array(jp)]))

    def row_weights(self, x):
        return np.full(x.size - 1, 1.0)

    def variable_scale(self, x):
        return 1.0 + np.abs(x)

    def eigenvalues(self, x):
        J = np.array(self._F(x[:-1], self._p(x[-1]))[1])
        eig = np.linalg.eigvals(J)
        return eig[np.lexsort((-eig.imag, -eig.real))]

    def tests(self, x):
        eig = self.eigenvalues(x)
        scale = max(1.0, float(np.max(np.abs(eig))))
        pairs = eig[np.abs(eig.imag) > 1e-8 * scale]
        out = {}
        if pairs.size:
            out["hopf"] = float(np.max(pairs.real))
        return out

    def locate(self, engine, key, old, new, value_old, value_new):
        x = engine.locate(key, old, new, value_old, value_new)
        eig = self.eigenvalues(x)
        scale = max(1.0, float(np.max(np.abs(eig))))
        pairs = eig[np.abs(eig.imag) > 1e-8 * scale]
        j = int(np.argmax(pairs.real))
        omega = float(abs(pairs[j].imag))
        J = np.array(self._F(x[:-1], self._p(x[-1]))[1])
        lam, V = np.linalg.eig(J)
        v = V[:, int(np.argmin(np.abs(lam - complex(pairs[j].real, omega))))]

        l1 = first_lyapunov_coefficient(self.model, x[:-1], self._p(x[-1]), self.u, omega=omega)
        criticality = hopf_criticality(l1)
        what = {"supercritical": "a stable cycle is born on the unstable side (a soft loss of stability)",
                "subcritical": "an unstable cycle exists on the stable side (a hard loss of stability: jumps "
                               "and hysteresis)",
                "degenerate": "l1 vanishes: a Bautin point is near, the third-order terms decide nothing"}[criticality]
        return {"kind": "hopf", self.name: float(x[-1]), "y": x[:-1].tolist(), "omega": omega,
                "period": 2 * math.pi / omega, "real_part": float(pairs[j].real),
                "eigenvector": [[float(c.real), float(c.imag)] for c in v],
                "lyapunov_coefficient": l1, "criticality": criticality,
                "detail": f"Hopf point at {self.name} = {x[-1]:.10g}: eigenvalues ±{omega:.6g}i cross the imaginary "
                          f"axis (period of the born oscillation ≈ {2 * math.pi / omega:.6g} s); first Lyapunov "
                          f"coefficient {l1:.4g}, {criticality}: {what}"}

    def event_state(self, x) -> dict:
        return {}  # the state is the event's "y"

    def describe(self, x):

        eig = self.eigenvalues(x)
        verdict = eigen_verdict(eig)
        row = {self.name: float(x[-1])}
        row.update({state: float(v) for state, v in zip(self.model.states, x[:-1])})
        row.update(max_real=float(np.max(eig.real)), eigenvalues=" ".join(f"{v.real:.6g}{v.imag:+.6g}j" for v in eig),
                   stability=verdict.verdict, residual=float(np.max(np.abs(self.residual(x)))))
        return row

    def accept(self, x):
        return x


class _ShootingFamily:
    """Shared part of the BVP and periodic families: a Transcription whose last unknown is λ and
    whose last condition row (a placeholder ``λ - λ₀``) is dropped -- the engine's own row
    (arclength or natural) takes its place."""

    def _build(self, bvp):

        # Sparse always: the engine slices and borders its Jacobians as sparse matrices.
        self.tr = Transcription(bvp, segments=self.segments, integrator=self.integrator, step=self.step,
                                rtol=self.rtol, atol=self.atol, jit=self.jit, dense=False)

    def residual(self, x):
        return self.tr.residual(x)[:-1]

    def jacobian(self, x):
        F, J = self.full_jacobian(x)
        last = self._last_jacobian
        if last[4] is None:
            last[4] = J[:-1, :]
        return F, last[4]

    def full_jacobian(self, x):
        """F (without the placeholder row) and the transcription's whole Jacobian, whose last row
        is the placeholder's: the engine replaces it by its own."""
        # The corrector's convergence check evaluates the Jacobian at the point it accepts, and the
        # tangent there asks for it again: kept while the point and the transcription are the same
        # (accepting a point may renew the transcription: a periodic family's phase condition).
        key = x.tobytes()
        last = getattr(self, "_last_jacobian", None)
        if last is not None and last[0] == key and last[2] is self.tr:
            return last[3], last[1]
        r, J = self.tr.residual_and_jacobian(x)
        self._last_jacobian = [key, J, self.tr, r[:-1], None]  # the slice without that row when asked
        return r[:-1], J

    def row_weights(self, x):
        return self.tr.weights(x)[:-1]

    def variable_scale(self, x):
        return 1.0 + np.abs(x)

    def tests(self, x):
        return {}

    # The discretization settings the caller fixed (kept as given: the accuracy is then only checked).
    fixed: frozenset = frozenset()

    def event_state(self, x) -> dict:
        """What a special point needs to restart from it (a branch switch): the nodes and unknowns."""
        Y, pu = self.tr.unpack(x)
        return {"nodes": Y[: self.answer_states].tolist(), "unknowns": pu.tolist()}

    def error(self, x, lu, accuracy):
        """The estimated global error of the point x (accuracy.estimate), measured on the model's
        states and the unknowns (the period, λ): a phase quadrature state is not part of the answer."""

        Y, pu = self.tr.unpack(x)
        scale = state_scales(self.tr, Y, self.tr.q_of(pu))
        scale[self.answer_states:] = np.inf
        error = estimate(self.tr, x, lu, accuracy, scale)
        # What one more Newton step would move x by (lu factorizes [J; the engine's row], and x lies
        # on that row's plane): the part of the estimate a polish of x can remove.
        rows = self.tr.residual(x)
        rows[-1] = 0.0
        error["newton"] = residual_error(self.tr, x, lu, scale, residual=rows)
        return error

    def refine(self, settings: dict, x):
        """Rebuild the transcription with new discretization settings (step, rtol, atol,
        integrator); returns x for it (the same nodes: the segments do not change)."""
        for key, value in settings.items():
            setattr(self, key, value)
        return self._rebuilt(x)

    def spread_direction(self, x):
        """Direction in which the node states move apart from their mean (an orbit grows)."""
        Y, pu = self.tr.unpack(x)
        spread = Y - Y.mean(axis=1, keepdims=True)
        return np.concatenate([spread.T.reshape(-1), np.zeros(pu.size - 1)])


def _with_placeholder(bc, model: Model, param: str, value: float, scale_values: bool = False) -> NonlinearBC:
    """The conditions of ``bc`` (values scaled by the homotopy parameter if asked) plus ``param - value``."""
    states, names = model.states, model.param_names

    def g(ya, yb, p):
        base = bc.residual(ya.vector, yb.vector, p.vector, (states, names))
        if scale_values:
            if isinstance(bc, LinearBC):
                base = base + (1 - p[param]) * ca.DM(bc.C)
            else:
                zero = ca.DM.zeros(len(states))
                base = base - (1 - p[param]) * bc.residual(zero, zero, p.vector, (states, names))
        return ca.vertcat(base, p[param] - value)

    return NonlinearBC(g)


_BOUNDARY_VALUE = re.compile(r"^(?P<state>[A-Za-z_][A-Za-z0-9_]*(\[[0-9]+\])?)\((?P<end>a|b)\)$")


def _boundary_row(bvp, state: str, end: str, param: str):
    """(row, coefficient) of the linear condition that fixes ``state`` at ``end`` alone."""
    if not isinstance(bvp.bc, LinearBC):
        raise InputError(f"continuation in the boundary value {param!r} needs linear conditions A·y(a) + B·y(b) = C")
    k = bvp.model.state_index(state)
    here, there = (bvp.bc.A, bvp.bc.B) if end == "a" else (bvp.bc.B, bvp.bc.A)
    rows = [j for j in range(here.shape[0])
            if here[j, k] != 0 and np.count_nonzero(here[j]) == 1 and not np.any(there[j])]
    if len(rows) != 1:
        fixed = [f"{bvp.model.states[int(np.flatnonzero(M[j])[0])]}({e})" for j in range(bvp.bc.A.shape[0])
                 for M, other, e in ((bvp.bc.A, bvp.bc.B, "a"), (bvp.bc.B, bvp.bc.A, "b"))
                 if np.count_nonzero(M[j]) == 1 and not np.any(other[j])]
        raise InputError(f"no condition fixes {param} alone; boundary values that can be continued: "
                         f"{', '.join(fixed) or '(none)'}")
    return rows[0], float(here[rows[0], k])


def _boundary_value_bc(bc: LinearBC, model: Model, lam_name: str, row: int, coefficient: float, value: float):
    """A·y(a) + B·y(b) = C with C[row] = coefficient·λ, plus the placeholder ``λ - value``."""
    states, names = model.states, model.param_names
    C = ca.DM(bc.C)

    def g(ya, yb, p):
        rows = ca.mtimes(ca.DM(bc.A), ya.vector) + ca.mtimes(ca.DM(bc.B), yb.vector) - C
        rows[row] = rows[row] + C[row] - coefficient * p[lam_name]
        return ca.vertcat(rows, p[lam_name] - value)

    del states, names
    return NonlinearBC(g)


class BVPFamily(_ShootingFamily):
    """Solutions of a BVP as a model parameter, one boundary value (``"v1(b)"``: the value a
    linear condition fixes), the conditions' values (``homotopy:bc``: C → s·C) or the nonlinear
    terms (``homotopy:nonlinear``) change."""

    kind = "bvp"

    def __init__(self, bvp: BVP, param: str, *, segments=None, integrator="rk4", step=None, rtol=None, atol=None,
                 jit=False, start_value=None):
        self.bvp, self.name = bvp, param
        self.segments, self.integrator, self.step, self.rtol, self.atol, self.jit = \
            segments, integrator, step, rtol, atol, jit
        model = bvp.model
        params = dict(bvp.params)
        for unknown in bvp.unknowns:
            params.pop(unknown, None)
        boundary = _BOUNDARY_VALUE.match(param)
        if param in HOMOTOPIES:
            kind = param.split(":")[1]
            model = homotopy_model(model, kind)
            lam_name = model.param_names[-1]
            value = 0.0 if start_value is None else float(start_value)
            bc = _with_placeholder(bvp.bc, model, lam_name, value, scale_values=(kind == "bc"))
        elif boundary and param not in model.param_names:
            row, coefficient = _boundary_row(bvp, boundary.group("state"), boundary.group("end"), param)
            model = homotopy_model(model, "bc")  # one spare parameter (the rhs does not use it) carries λ
            lam_name = model.param_names[-1]
            value = float(bvp.bc.C[row]) / coefficient if start_value is None else float(start_value)
            bc = _boundary_value_bc(bvp.bc, model, lam_name, row, coefficient, value)
        else:
            _param_index(model, param)
            if param in bvp.unknowns:
                raise InputError(f"{param!r} is an unknown of the BVP; continue in another parameter")
            lam_name = param
            value = float(params.pop(param)) if start_value is None else float(start_value)
            params.pop(param, None)
            bc = _with_placeholder(bvp.bc, model, lam_name, value)
        self.lam_name = lam_name
        self.start_value = value
        unknowns = {**dict(bvp.unknowns), lam_name: value}
        self.family_bvp = BVP(model, (bvp.a, bvp.b), bc, params=params, unknowns=unknowns, inputs=dict(bvp.inputs),
                              title=f"{bvp.title} (continuation in {param})")
        self.answer_states = model.n_states
        self._build(self.family_bvp)

    def _rebuilt(self, x):
        self._build(self.family_bvp)
        return x

    def initial(self, guess):
        return self.tr.initial(guess)

    def describe(self, x):
        Y, pu = self.tr.unpack(x)
        row = {self.name: float(x[-1])}
        multipoint = getattr(self, "multipoint", None)
        if multipoint is None:
            states = self.bvp.model.states
            row.update({f"{s}(a)": float(v) for s, v in zip(states, Y[:, 0])})
            row.update({f"{s}(b)": float(v) for s, v in zip(states, Y[:, -1])})
        else:
            for label, values in multipoint.states_at_times(Y):
                row.update({f"{s}({label})": float(v) for s, v in zip(multipoint.model.states, values)})
        row.update({name: float(v) for name, v in zip(self.bvp.unknowns, pu[:-1])})
        row["max_abs_state"] = float(np.max(np.abs(Y)))
        row["residual"] = float(np.max(np.abs(self.residual(x) * self.row_weights(x))))
        return row

    def accept(self, x):
        return x


class PeriodicFamily(_ShootingFamily):
    """Periodic orbits as a model parameter changes: x = (nodes, T, λ).  The phase condition is
    renewed against every accepted orbit, which keeps consecutive orbits in phase: the Poincaré
    plane through its start orthogonal to the flow there, or the integral condition
    ∫⟨y, ŷ'⟩dτ = 0 with ŷ the accepted orbit (AUTO-07p's and MATCONT's choice)."""

    kind = "periodic"

    def __init__(self, model: Model, param: str, y_nodes, period, params, inputs=None, *, segments,
                 integrator="rk4", step=None, rtol=None, atol=None, jit=False, phase="poincare"):

        if phase not in ("poincare", "integral"):
            raise InputError(f"`phase` of a periodic branch must be 'poincare' or 'integral', got {phase!r}")
        self.model, self.name, self.lam_name = model, param, param
        self.k = _param_index(model, param)
        self.phase = phase
        self.scaled = time_scaled(model)
        self.T_name = period_name(model)
        self.params = {k: v for k, v in dict(params).items() if k != param}
        self.inputs = dict(inputs or {})
        self.segments, self.integrator, self.step, self.rtol, self.atol, self.jit = \
            segments, integrator, step, rtol, atol, jit
        self.value0 = float(dict(params)[param])
        Y = np.asarray(y_nodes, dtype=float)
        if phase == "integral" and Y.shape[0] == model.n_states:
            Y = np.vstack([Y, np.zeros((1, Y.shape[1]))])
        self.start_nodes = Y
        self.answer_states = model.n_states
        self._set_reference(Y, float(period), self.value0, shape=None)

    forced = False

    def _rebuilt(self, x):
        return self.accept(x)  # the reference orbit's conditions rebuilt with the new flow

    def _floquet(self, x):
        """The multipliers at x, kept for the point: its test functions, its row and its event read them."""
        cached = getattr(self, "_floquet_of", None)
        key = x.tobytes()
        if cached is not None and cached[0] is self.tr and cached[1] == key:
            return cached[2]
        Y, pu = self.tr.unpack(x)
        multipliers = floquet_multipliers(self._blocks(x, Y, self.tr.q_of(pu)))
        self._floquet_of = (self.tr, key, multipliers)
        return multipliers

    def _multipliers(self, x):
        return self._floquet(x).values

    def tests(self, x):
        """Period doubling: det(M + I) = Π(1 + μ) changes sign when a real multiplier passes -1
        (a complex pair contributes |1 + μ|² > 0); Neimark-Sacker: Π(|μ|² - 1) over the complex
        pairs, when one crosses the unit circle."""
        try:
            values = self._multipliers(x)
        except InputError:
            return {}
        if not np.all(np.isfinite(values)):
            return {}
        out = {"period_doubling": float(np.prod(1.0 + values).real)}
        pairs = values[values.imag > 1e-7 * np.maximum(1.0, np.abs(values))]
        if pairs.size:
            out["neimark_sacker"] = float(np.prod(np.abs(pairs) ** 2 - 1.0))
        return out

    def locate(self, engine, key, old, new, value_old, value_new):
        x = engine.locate(key, old, new, value_old, value_new)
        values = self._multipliers(x)
        where = f"{self.name} = {x[-1]:.10g}"
        if key == "period_doubling":
            crossing = values[int(np.argmin(np.abs(values + 1.0)))]
            detail = (f"period doubling at {where}: a multiplier passes -1 ({crossing.real:.6g}); an orbit of twice "
                      f"the period ({2 * self.period_of(x):.6g} s) branches off")
        else:
            pairs = values[values.imag > 0]
            crossing = pairs[int(np.argmin(np.abs(np.abs(pairs) - 1.0)))]
            ratio = abs(math.atan2(crossing.imag, crossing.real)) / (2 * math.pi)
            detail = (f"Neimark-Sacker (torus) point at {where}: multipliers {crossing.real:.6g}±{abs(crossing.imag):.6g}i "
                      f"cross the unit circle; a torus with rotation number {ratio:.6g} branches off")
        return {"kind": key, self.name: float(x[-1]), **self.event_state(x), **engine._special_point(x),
                "multiplier": [float(crossing.real), float(crossing.imag)], "detail": detail}

    def period_of(self, x) -> float:
        return float(self.tr.unpack(x)[1][0])

    # An orbit branch that runs into a Hopf point shrinks onto the equilibrium; one step further the
    # corrector finds the same small orbits again, half a period out of phase, and the branch turns
    # back through a "fold" that is none.  It ends where its orbits have shrunk below this share of
    # the widest on the branch and their squared size, linear in λ near a Hopf point, extrapolates
    # to zero within the next step.
    SHRUNK = 0.25

    def branch_end(self, x):
        """Why the branch ends at x (it shrinks to a Hopf point), or None."""
        Y, _ = self.tr.unpack(x)
        spread = float(np.max(np.ptp(Y[: self.answer_states], axis=1)))
        history = self.__dict__.setdefault("_spreads", [])
        history.append((float(x[-1]), spread))
        widest = max(value for _, value in history)
        if len(history) < 2 or not (spread < self.SHRUNK * widest and spread < history[-2][1]):
            return None
        (lam_1, s_1), (lam_2, s_2) = history[-2], history[-1]
        hopf = lam_2 - s_2 ** 2 * (lam_2 - lam_1) / (s_2 ** 2 - s_1 ** 2)
        if not abs(hopf - lam_2) <= abs(lam_2 - lam_1):
            return None
        return (f"the orbits shrink onto an equilibrium (half range {spread / 2:.2g}, down from {widest / 2:.2g}): the "
                f"branch ends at a Hopf point near {self.name} ≈ {hopf:.6g}; continue the equilibria from there for "
                "its location and criticality")

    def _set_reference(self, Y, T, lam, shape):

        n = self.model.n_states
        p = self.model.param_values({**self.params, self.name: lam})
        u = self.model.input_values(self.inputs)
        lam_name = self.name
        if self.phase == "integral":
            model = integral_phase_model(self.model)
            if shape is None:
                shape = _node_shape(Y[:n])
            coefficients = reference_coefficients(self.model, shape, T, p, u)
            values = {f"phase_coef[{i + 1}]": float(c) for i, c in enumerate(coefficients)}
            base = _integral_conditions(n)
            states, names = model.states, model.param_names

            def g(ya, yb, p_):
                return ca.vertcat(base.residual(ya.vector, yb.vector, p_.vector, (states, names)), p_[lam_name] - lam)
            params = {**self.params, **values}
        else:
            y0 = Y[:n, 0]
            direction = T * np.array(self.model.rhs_function(0.0, y0, p, u)).reshape(-1)
            direction /= max(float(np.linalg.norm(direction)), 1e-300)
            plane = {**{f"phase_normal[{i + 1}]": float(c) for i, c in enumerate(direction)},
                     "phase_level": float(direction @ y0), "phase_reference": lam}
            # The plane is in the parameters: while the problem is the same, it is kept (and its
            # conditions' functions); while the discretization is the same too, the transcription.
            problem = (tuple(sorted(self.params.items())), tuple(sorted(self.inputs.items())), type(self))
            discretization = (self.segments, self.integrator, self.step, self.rtol, self.atol, self.jit)
            kept = getattr(self, "_plane_kept", None)
            if kept is not None and kept[0] == problem:
                if kept[1] == discretization:
                    self.tr = self.tr.at_values(plane)
                else:
                    self._build(kept[2].at_values(plane))
                    self._plane_kept = (problem, discretization, kept[2])
                return
            model = poincare_phase_model(self.model)

            def g(ya, yb, p_):
                normal = ca.vertcat(*[p_[f"phase_normal[{i + 1}]"] for i in range(n)])
                return ca.vertcat(ya.vector - yb.vector, ca.dot(normal, ya.vector) - p_["phase_level"],
                                  p_[lam_name] - p_["phase_reference"])
            params = {**self.params, **plane}
        bvp = BVP(model, (0.0, 1.0), NonlinearBC(g), params=params, unknowns={self.T_name: T, self.name: lam},
                  inputs=self.inputs, title=f"{self.model.name}: periodic orbits in {self.name}")
        self._build(bvp)
        if self.phase != "integral":
            self._plane_kept = (problem, discretization, bvp)

    def accept(self, x):
        """Renew the phase condition against the orbit x; returns x consistent with it (for the
        integral condition the quadrature state's node values are recomputed for the new reference)."""
        Y, pu = self.tr.unpack(x)
        if self.phase != "integral":
            self._set_reference(Y, float(pu[0]), float(pu[1]), None)
            return x
        q = self.tr.q_of(pu)
        n = self.model.n_states
        old_flow = self.tr.flow
        self._set_reference(Y, float(pu[0]), float(pu[1]), lambda tau: old_flow.dense(Y, q, np.asarray(tau))[:n])
        Y = Y.copy()
        Y[n, :] = 0.0
        increments = self.tr.flow.propagate(Y[:, :-1], self.tr.q_of(pu))[n]
        Y[n, 1:] = np.cumsum(increments)
        return self.tr.pack(Y, pu)

    def _blocks(self, x, Y, q):
        """The segments' sensitivity matrices at x: from the Jacobian the engine has just evaluated
        there (for the tangent), else from a sweep of their own."""

        n = self.model.n_states
        last = getattr(self, "_last_jacobian", None)
        if last is not None and last[0] == x.tobytes():
            return segment_blocks(self.tr, last[1])[:n, :n]
        _, S = self.tr.flow.sensitivities(Y[:, :-1], q)
        return S[:n, :n, :]

    def describe(self, x):

        Y, pu = self.tr.unpack(x)
        q = self.tr.q_of(pu)
        n = self.model.n_states

        def orbit(tau):
            return self.tr.flow.dense(Y, q, np.mod(tau, 1.0))[:n]

        period = self.period_of(x)
        samples = orbit(np.linspace(0.0, 1.0, 20 * self.tr.M + 1))
        extremes = refined_extremes(orbit, 1.0, self.model.states, samples.shape[1], values=samples)
        row = {self.name: float(x[-1]), "period": period}
        row.update({f"{s}(0)": float(v) for s, v in zip(self.model.states, Y[:n, 0])})
        row.update({f"amplitude_{s}": max(-low, high) for s, (low, high) in extremes.items()})
        # The half peak-to-peak about the orbit's mean: what a gauge on an oscillating mass shows
        # when the rest position is offset (a mass on a belt, the Brusselator); refined like the
        # amplitude (the grid's own extremes were some 5e-6 off).
        row.update({f"half_range_{s}": 0.5 * (high - low) for s, (low, high) in extremes.items()})
        multipliers = self._floquet(x)
        if self.forced:
            # The forcing fixes the phase: no multiplier is 1 by construction, every one counts.
            trivial, verdict = None, _forced_verdict(multipliers.values)
            others = multipliers.values
        else:
            trivial, verdict = orbit_verdict(multipliers)
            others = np.delete(multipliers.values, trivial)
        if self.model.n_states <= LIOUVILLE_MAX_STATES:

            n_p, n_u = len(self.model.param_names), len(self.model.inputs)
            trace = trace_integral(self.model, self.tr.t_nodes * period, Y[:n], q[:n_p], q[len(q) - n_u:])
            row["liouville_difference"] = float(np.sum(multipliers.log_abs)) - trace
            verdict = liouville_checked(verdict, float(np.sum(multipliers.log_abs)), trace)
        row.update(max_multiplier=float(np.max(np.abs(others))) if others.size else math.nan,
                   trivial_multiplier=math.nan if trivial is None else float(abs(multipliers.values[trivial])),
                   multipliers=" ".join(f"{v.real:.6g}{v.imag:+.6g}j" for v in multipliers.values),
                   stability=verdict.verdict,
                   residual=float(np.max(np.abs(self.residual(x) * self.row_weights(x)))))
        return row


class ForcedFamily(PeriodicFamily):
    """Responses of a periodically forced model with the forcing's period: x = (nodes, λ).

    The period is no unknown: it is the forcing period, which the continuation parameter may change
    (``rule``: "fixed", "inverse" -- T = c/λ, λ a forcing frequency -- or "proportional", T = c·λ).
    The conditions are periodicity alone; the forcing fixes the phase, so no multiplier is trivial."""

    forced = True
    branch_end = None  # a response that shrinks with its forcing is no Hopf point

    def __init__(self, model: Model, param: str, y_nodes, period, params, inputs=None, *, rule, segments,
                 integrator="rk4", step=None, rtol=None, atol=None, jit=False):
        self.model, self.name, self.lam_name = model, param, param
        self.k = _param_index(model, param)
        self.phase = "forcing"
        self.rule = rule
        self.params = {k: v for k, v in dict(params).items() if k != param and k in model.param_names}
        self.inputs = dict(inputs or {})
        self.segments, self.integrator, self.step, self.rtol, self.atol, self.jit = \
            segments, integrator, step, rtol, atol, jit
        self.value0 = float(dict(params)[param])
        # Only the rule's own constant: the others may divide by a λ that starts at 0.
        self.constant = {"fixed": lambda: float(period), "inverse": lambda: float(period) * self.value0,
                         "proportional": lambda: float(period) / self.value0}[rule]()
        self.start_nodes = np.asarray(y_nodes, dtype=float)
        self.answer_states = model.n_states
        self.scaled, self._constant_name = _forced_scaled(model, param, rule)
        self._set_reference(self.start_nodes, float(period), self.value0, shape=None)

    def forcing_period(self, lam: float) -> float:
        c = self.constant
        return c if self.rule == "fixed" else (c / lam if self.rule == "inverse" else c * lam)

    def period_of(self, x) -> float:
        return self.forcing_period(float(x[-1]))

    def _set_reference(self, Y, T, lam, shape):
        lam_name = self.name
        periodicity = _conditions(self.model, None, T, None, None, None, autonomous=False)[0]
        states, names = self.scaled.states, self.scaled.param_names

        def g(ya, yb, p_):
            return ca.vertcat(periodicity.residual(ya.vector, yb.vector, p_.vector, (states, names)), p_[lam_name] - lam)

        bvp = BVP(self.scaled, (0.0, 1.0), NonlinearBC(g), params={**self.params, self._constant_name: self.constant},
                  unknowns={self.name: lam}, inputs=self.inputs,
                  title=f"{self.model.name}: forced responses in {self.name}")
        self._build(bvp)

    def accept(self, x):
        return x  # periodicity does not depend on the orbit: nothing to renew

    def _rebuilt(self, x):
        self._set_reference(None, self.period_of(x), float(x[-1]), None)
        return x


def _forced_scaled(model: Model, param: str, rule: str):
    """``dy/dτ = T·f(T·τ, y, p, u)`` with T = c, c/λ or c·λ (c a parameter of its own)."""
    key = f"_forced_scaled_{param}_{rule}"
    name = "forcing_constant"
    while name in model.param_names or name in model.inputs or name in model.states:
        name += "_"
    cached = model.__dict__.get(key)
    if cached is not None:
        return cached, name
    n_p = len(model.param_names)

    def rhs(t, y, p, u):
        c = p[name]
        T = c if rule == "fixed" else (c / p[param] if rule == "inverse" else c * p[param])
        return T * model.rhs_function(T * t, y.vector, p.vector[:n_p], u.vector)

    scaled = Model(model.states, rhs, {**model.defaults, name: 1.0}, model.inputs, name=f"{model.name}_forced",
                   pairs=model.pairs, aliases=model.aliases, units=model.units, positive=model.positive)


    model.__dict__[key] = scaled
    return scaled, name


# The forcing period is inferred from periodicity of f in t at a second parameter value, at these
# sample points (fixed: the verdict must not depend on chance), to this relative tolerance.
_FORCING_SAMPLES = 7
_FORCING_RATIO = 1.2345


def forcing_period_rule(model: Model, param: str, params: dict, inputs, period: float) -> str:
    """How the forcing period depends on ``param``: "fixed", "inverse" (λ is a frequency) or
    "proportional" (λ is a period), checked by periodicity of f(t, y, p) in t at another value of λ."""
    p0 = model.param_values({k: v for k, v in params.items() if k in model.param_names})
    u = model.input_values(inputs)
    k = model.param_names.index(param)
    lam0 = float(p0[k])
    rng = np.random.default_rng(20261217)
    times = rng.uniform(0.0, period, _FORCING_SAMPLES)
    states = rng.normal(size=(_FORCING_SAMPLES, model.n_states))
    candidates = [("fixed", lambda lam: period)]
    if lam0 != 0.0:
        candidates += [("inverse", lambda lam: period * lam0 / lam), ("proportional", lambda lam: period * lam / lam0)]
    lam1 = lam0 * _FORCING_RATIO if lam0 != 0.0 else 0.5
    p1 = p0.copy()
    p1[k] = lam1
    for rule, period_at in candidates:
        T = period_at(lam1)
        ok = True
        for t, y in zip(times, states):
            a = np.array(model.rhs_function(t, y, p1, u)).reshape(-1)
            b = np.array(model.rhs_function(t + T, y, p1, u)).reshape(-1)
            if not np.all(np.abs(a - b) <= 1e-9 * (1.0 + np.abs(a))):
                ok = False
                break
        if ok:
            return rule
    raise InputError(f"the forcing period changes with {param!r} in a way casbvp cannot infer (it is neither fixed, "
                     f"nor proportional to 1/{param} or to {param}): continue the forced response in another parameter")


def _node_shape(Y):
    """A periodic interpolant through node states (the last node repeats the first), for a
    reference orbit known only at its nodes."""
    from scipy.interpolate import CubicSpline

    tau = np.linspace(0.0, 1.0, Y.shape[1])
    Y = Y.copy()
    Y[:, -1] = Y[:, 0]
    spline = CubicSpline(tau, Y, axis=1, bc_type="periodic")
    return lambda t: spline(np.mod(np.asarray(t), 1.0))
