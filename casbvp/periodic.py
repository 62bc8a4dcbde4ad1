"""Periodic orbits as BVPs: ``y(0) = y(T)`` with the period T unknown.

Time is scaled to τ = t/T ∈ [0, 1], so the model becomes ``dy/dτ = T·f(Tτ, y, p, u)`` with T as
one more (unknown) parameter, and the orbit is an ordinary BVP for the same multiple-shooting
solvers: n periodicity rows plus one phase condition that removes the orbit's freedom of time
shift.  Floquet multipliers come from the segments' sensitivity matrices at the converged orbit
(see :mod:`casbvp.stability`).
"""

from __future__ import annotations

import functools
import math
import os
import time

import casadi as ca
import numpy as np

from ._time_limit import deadline_of, expired
from .bc import LinearBC
from .errors import InputError, NotFoundError, SolveError
from .models.ode import Model
from .problem import BVP
from .solution import Solution, Status
from .stability import Verdict, floquet_multipliers, liouville_checked, orbit_verdict

# At least this many segments around an orbit: the monodromy matrix is then a product of
# moderate factors, and a Newton step sees the orbit's shape, not only its ends.
MIN_ORBIT_SEGMENTS = 20
# Beyond this conditioning the shooting Jacobian of an orbit is singular to rounding: the orbit
# belongs to a continuum (the harmonic oscillator's center), not an isolated limit cycle.
NOT_ISOLATED_CONDITIONING = 1e12


def time_scaled(model: Model) -> Model:
    """``dy/dτ = T·f(T·τ, y, p, u)`` with T the last parameter (named ``period``), built once per model."""
    scaled = model.__dict__.get("_time_scaled")
    if scaled is not None:
        return scaled
    name = period_name(model)
    n_p = len(model.param_names)

    def rhs(t, y, p, u):
        T = p[name]
        return T * model.rhs_function(T * t, y.vector, p.vector[:n_p], u.vector)

    scaled = Model(model.states, rhs, {**model.defaults, name: 1.0}, model.inputs, name=f"{model.name}_periodic",
                   pairs=model.pairs, aliases=model.aliases, units=model.units, positive=(*model.positive, name))
    model.__dict__["_time_scaled"] = scaled
    return scaled


# Harmonics of the reference derivative in the integral phase condition.
INTEGRAL_PHASE_HARMONICS = 24


def integral_phase_model(model: Model, harmonics: int = INTEGRAL_PHASE_HARMONICS) -> Model:
    """The time-scaled model plus one quadrature state ``w`` with ``dw/dτ = ⟨y(τ), g(τ)⟩``.

    ``g`` is the reference orbit's derivative ŷ'(τ) as a Fourier series of ``harmonics`` terms whose
    coefficients are parameters (``phase_coef[1..2nK]``), so a new reference changes values, not the
    model.  ``w(0) = w(1) = 0`` is then the integral phase condition of AUTO-07p and MATCONT,
    ∫₀¹ ⟨y, ŷ'⟩ dτ = 0 (equivalently ∫⟨y - ŷ, ŷ'⟩ = 0, as ∫⟨ŷ, ŷ'⟩ = 0 for a periodic ŷ),
    integrated along the orbit by the solve's own integrator.
    """
    key = f"_integral_phase_{harmonics}"
    cached = model.__dict__.get(key)
    if cached is not None:
        return cached
    scaled = time_scaled(model)
    n, K = model.n_states, int(harmonics)
    w_name = "phase_integral"
    while w_name in model.states or w_name in scaled.param_names:
        w_name += "_"
    coefficients = {f"phase_coef[{i + 1}]": 0.0 for i in range(2 * n * K)}
    n_p = len(scaled.param_names)

    def rhs(t, y, p, u):
        state = y.vector[:n]
        f = scaled.rhs_function(t, state, p.vector[:n_p], u.vector)
        c = ca.reshape(p.vector[n_p:], n, 2 * K)
        # cos/sin of 2πkτ by the angle-addition recurrence: two trig calls instead of 2K.
        c1, s1 = ca.cos(2 * math.pi * t), ca.sin(2 * math.pi * t)
        ck, sk = c1, s1
        g = ca.SX.zeros(n)
        for k in range(K):
            g += c[:, 2 * k] * ck + c[:, 2 * k + 1] * sk
            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
        return ca.vertcat(f, ca.dot(state, g))

    extended = Model((*model.states, w_name), rhs, {**scaled.defaults, **coefficients}, model.inputs,
                     name=f"{model.name}_periodic_integral", pairs=model.pairs, aliases=model.aliases,
                     units=model.units, positive=scaled.positive)
    model.__dict__[key] = extended
    return extended


def poincare_phase_model(model: Model) -> Model:
    """The time-scaled model with the Poincaré plane ⟨n, y(0)⟩ = c of a branch's reference orbit as
    parameters (``phase_normal[1..n]``, ``phase_level``) and the reference's continuation value
    (``phase_reference``, for the placeholder row): a new reference changes values, not the problem,
    so a branch renews its phase condition at every point without building anything."""
    from .models.ode import with_unused_parameters

    scaled = time_scaled(model)
    reference = {**{f"phase_normal[{i + 1}]": 0.0 for i in range(model.n_states)}, "phase_level": 0.0,
                 "phase_reference": 0.0}
    clash = set(reference) & (set(scaled.param_names) | set(model.states) | set(model.inputs))
    if clash:
        raise InputError(f"the model's names {sorted(clash)} are taken by a periodic branch's phase condition")
    return with_unused_parameters(scaled, reference, "plane")


def reference_coefficients(model: Model, shape, T: float, p, u, harmonics: int = INTEGRAL_PHASE_HARMONICS):
    """Fourier coefficients of the reference derivative ŷ'(τ) = T·f(ŷ(τ)), scaled to unit RMS, in
    the layout of :func:`integral_phase_model` (column-major (n, 2K): cos, sin per harmonic)."""
    n, K = model.n_states, int(harmonics)
    N = 8 * K
    tau = np.arange(N) / N
    Y = shape(tau)
    F = np.column_stack([T * np.array(model.rhs_function(T * ti, Y[:, j], p, u)).reshape(-1)
                         for j, ti in enumerate(tau)])
    rms = float(np.sqrt(np.mean(F ** 2)))
    if not (rms > 0 and math.isfinite(rms)):
        raise InputError("the guess orbit does not move (f = 0 along it): no integral phase condition; give another guess")
    spectrum = np.fft.rfft(F / rms, axis=1) / N
    C = np.empty((n, 2 * K))
    C[:, 0::2] = 2 * spectrum[:, 1:K + 1].real
    C[:, 1::2] = -2 * spectrum[:, 1:K + 1].imag
    return C.reshape(-1, order="F")


def period_name(model: Model) -> str:
    name = "period"
    while name in model.param_names or name in model.inputs or name in model.states:
        name += "_"
    return name


def is_autonomous(model: Model) -> bool:
    return not bool(ca.depends_on(model.f, model.t))


class PeriodicSolution(Solution):
    """A periodic orbit: a :class:`Solution` in physical time ``t ∈ [0, T]`` with

    Attributes
    ----------
    period : float
        T in seconds.
    amplitude : dict
        Largest |state| over the orbit, keyed by state name.
    multipliers : ndarray of complex
        Floquet multipliers by decreasing modulus (the trivial one included).
    log_multipliers : ndarray
        ``log|λ|`` of each, exact even where |λ| underflows.
    trivial_multiplier : complex
        The multiplier of the flow direction, 1 in exact arithmetic: an accuracy check.
    period_error : float or None
        Estimated global error of T relative to 1 + T (the solve's estimate for its unknown; 0 for
        a given forcing period; None when not estimated).
    amplitude_error : dict
        Estimated error of each amplitude relative to it: the trajectory's estimate at the nodes
        (relative to that state's largest value, so an upper bound relative to the amplitude) plus
        what the finer flow map changes at the maximum between the nodes (None when not estimated).
    multiplier_accuracy : dict
        What the multipliers' accuracy is checked by, not bounded by: ``trivial``, |λ_trivial - 1|
        (None for a forced response), and ``liouville``, |Σ log|λ| - ∫ tr ∂f/∂y dt|, the error of
        log |Π λ|.
    stability : str
        "stable", "unstable" or "inconclusive"; ``stability_reason`` says why.
    liouville : dict
        ``sum_log``: Σ log|λ|; ``trace_integral``: ∫₀ᵀ tr ∂f/∂y dt along the orbit (Liouville's
        formula says they are equal); ``difference``.
    """

    def __call__(self, t) -> np.ndarray:
        """States at times ``t`` (s); any t, by periodicity."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if t.ndim != 1:
            raise InputError(f"times must be a 1-D array, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise InputError("times must be finite")
        tau = np.mod(t, self.period) / self.period
        tau[np.isclose(t, self.period, rtol=1e-14, atol=0.0)] = 1.0
        nodes = getattr(self, "_dense_nodes", self.y_nodes)
        return self._flow.dense(nodes, self._q, tau)[: self.model.n_states]

    def summary(self) -> dict:
        out = super().summary()
        out.update({
            "period": self.period,
            "amplitude": {k: float(v) for k, v in self.amplitude.items()},
            "multipliers": [[float(v.real), float(v.imag)] for v in self.multipliers],
            "log_abs_multipliers": [float(v) for v in self.log_multipliers],
            "trivial_multiplier": [float(self.trivial_multiplier.real), float(self.trivial_multiplier.imag)],
            "stability": self.stability,
            "stability_reason": self.stability_reason,
            "liouville": {k: (float(v) if v is not None else None) for k, v in self.liouville.items()},
            "period_error": self.period_error,
            "amplitude_error": dict(self.amplitude_error),
            "multiplier_accuracy": dict(self.multiplier_accuracy),
        })
        return out

    def _save_extra(self, work) -> None:
        if self.success:
            from .plotting import plot_multipliers

            plot_multipliers(self, work / "multipliers.png")

    def __repr__(self):
        return (f"PeriodicSolution(success={self.success}, period={self.period:.10g}, stability={self.stability}, "
                f"segments={len(self.t_nodes) - 1}, max_residual={self.max_residual:.3e})")


def periodic(model: Model, *, guess=None, params=None, inputs=None, period: float | None = None, phase="poincare",
             segments: int | None = None, integrator: str | None = None, step: float | None = None, rtol=None,
             atol=None, method: str = "newton", tol: float = 1e-9, accuracy: float | None = None, max_iter: int = 50,
             jit: bool = False, throw: bool = True, verbose: int = 0, transient: float | None = None,
             estimate_error: bool = True, title: str | None = None,
             time_limit: float | None = None, deadline: float | None = None) -> PeriodicSolution:
    """A periodic orbit of ``model``, its period, amplitude and Floquet multipliers.

    Parameters
    ----------
    model : Model
    guess : None, state vector, PeriodicSolution, (callable of t, period), DataFrame or path
        None or a state vector: simulate from it (default: 0.1 in every state), drop the transient
        and take the period from successive crossings; a previous orbit; a function of time over
        one period with its period; or a trajectory, a DataFrame or a CSV file with a ``t``
        column and one column per state (the ``trajectory.csv`` that :meth:`Solution.save`
        writes, or a simulation over several periods), whose period guess unless ``period`` is
        given is where it repeats (see :func:`trajectory_period`).  Only a start state is
        simulated: from the others Newton starts at once, which is how an unstable orbit is
        reached.  An orbit found k times round (a guess k periods long) is solved again at its
        least period.
    period : float, optional
        First guess of T for an autonomous model; the (fixed) forcing period for a model that
        depends on t, whose periodic response then needs no phase condition.
    phase : "poincare", "integral" or {state: value}
        ``"poincare"``: y(0) lies on the plane through the guess's start orthogonal to the flow
        there; ``"integral"``: the integral condition of AUTO-07p/MATCONT, ∫⟨y, ŷ'⟩dτ = 0 against
        the guess ŷ (see :func:`integral_phase_model`); ``{"v1": 0.0}``: that state has that value
        at t = 0 (a point condition).
    segments, integrator, step, rtol, atol, method, tol, max_iter, jit, verbose
        As in :func:`casbvp.solve`; ``step`` in seconds of physical time.  By default the
        integrator is solve's choice (rk8 for an accuracy below 1e-6, rk4 when a step is given).
    accuracy : float, optional
        Target for the estimated global error of the orbit (default: solve's, 1e-8): the
        trajectory per state relative to its largest value, the period relative to 1 + T, and the
        amplitudes relative to themselves.  The step is refined until it is met; a step or
        tolerances given are kept and the status says when they do not reach it.  The
        multipliers' accuracy is reported (``multiplier_accuracy``), not controlled.
    transient : float, optional
        Length of simulation (s) before the period is measured; by default chosen until the
        oscillation settles.
    title : str, optional
        For output and figures (default: the model's name and its parameters).
    time_limit : float, optional
        A wall-clock limit in seconds on the simulation of the guess and the solve together, as in
        :func:`casbvp.solve`; a guess still being simulated at the limit raises
        :class:`casbvp.NotFoundError` (no orbit to keep yet).  ``deadline``: the same as a
        ``time.perf_counter()`` value, as in :func:`casbvp.solve`.

    Returns
    -------
    PeriodicSolution
    """
    from .solvers import solve

    started = time.perf_counter()
    if not isinstance(model, Model):
        raise InputError(f"`model` must be a casbvp Model, got {type(model).__name__}")
    autonomous = is_autonomous(model)
    if not autonomous and period is None:
        raise InputError("the model depends on t: give `period`, the forcing period (s)")
    if period is not None and not (isinstance(period, (int, float)) and not isinstance(period, bool)
                                   and math.isfinite(period) and period > 0):
        raise InputError(f"`period` must be a positive number of seconds, got {period!r}")
    _check_grid(segments, step)
    deadline = deadline_of(time_limit, deadline, started)
    if accuracy is not None:
        from .solvers import check_accuracy

        accuracy = check_accuracy(accuracy)  # before the simulation of the guess, not after it
    p = model.param_values(params)
    u = model.input_values(inputs)
    shape, T0 = _orbit_guess(model, guess, p, u, period, phase if autonomous else None, transient, deadline)
    if not autonomous:
        T0 = float(period)
    scaled = time_scaled(model)
    name = period_name(model)
    n = model.n_states
    base = dict(zip(model.param_names, p.tolist()))
    shown = f" ({', '.join(f'{k} = {v:g}' for k, v in base.items())})" if 0 < len(base) <= 3 else ""
    integral = autonomous and isinstance(phase, str) and phase == "integral"
    if integral:
        scaled = integral_phase_model(model)
        coefficients = reference_coefficients(model, shape, T0, p, u)
        extra = {f"phase_coef[{i + 1}]": float(c) for i, c in enumerate(coefficients)}
        bc = _integral_conditions(n)
        phase_note = (f"phase: integral condition ∫⟨y, ŷ'⟩dτ = 0 against the guess, ŷ' by "
                      f"{INTEGRAL_PHASE_HARMONICS} harmonics")
        bvp = BVP(scaled, (0.0, 1.0), bc, params={**base, **extra}, unknowns={name: T0}, inputs=inputs,
                  title=title or f"{model.name}: periodic orbit{shown}")
        guess_shape = shape
        shape = lambda tau: np.vstack([guess_shape(tau), np.zeros((1, np.size(tau)))])  # noqa: E731
    else:
        bc, phase_note = _conditions(model, shape, T0, phase, p, u, autonomous)
    if integral:
        pass  # built above
    elif autonomous:
        bvp = BVP(scaled, (0.0, 1.0), bc, params=base, unknowns={name: T0}, inputs=inputs,
                  title=title or f"{model.name}: periodic orbit{shown}")
    else:
        bvp = BVP(scaled, (0.0, 1.0), bc, params={**base, name: T0}, inputs=inputs,
                  title=title or f"{model.name}: periodic response, forcing period {T0:g} s")
    if segments is None:
        from .solvers.shooting import default_segments

        segments = max(MIN_ORBIT_SEGMENTS, default_segments(bvp))
    step_tau = None
    if step is not None:
        # A whole number of steps per segment, near the requested physical step at the first-guess period.
        per_segment = max(1, round(1.0 / (segments * float(step) / T0)))
        step_tau = 1.0 / (segments * per_segment)
    tau = np.linspace(0.0, 1.0, segments + 1)
    Y0 = shape(tau)
    inner = solve(bvp, method, segments=segments, integrator=integrator, step=step_tau, rtol=rtol, atol=atol, tol=tol,
                  accuracy=accuracy, max_iter=max_iter, guess=Y0, jit=jit, throw=False, verbose=verbose,
                  estimate_error=estimate_error, fallback=None, time_limit=time_limit, deadline=deadline)
    solution = _finish(model, inner, name, autonomous, phase_note, started)
    turns = _turns(solution) if autonomous and solution.success else 1
    if turns > 1:
        # A guess k periods long converges to the orbit k times round, which is periodic too: the
        # orbit asked for is the least period's.
        once = periodic(model, guess=(solution, solution.period / turns), params=params, inputs=inputs,
                        phase=phase, segments=segments, integrator=integrator, step=step, rtol=rtol, atol=atol,
                        method=method, tol=tol, accuracy=accuracy, max_iter=max_iter, jit=jit, throw=False,
                        verbose=verbose, estimate_error=estimate_error, title=title, deadline=deadline)
        once.message += (f"; this solve is at the least period: the guess had led to the orbit {turns} times round "
                         f"(T = {solution.period:.10g} s)")
        once.stats["turns_of_the_first_solve"] = turns
        solution = once
    if throw and not solution.success:
        raise SolveError(solution)
    return solution


# Up to this many turns are looked for; a trajectory is taken to repeat after T/k where it does to
# this multiple of the accuracy.
MAX_TURNS = 8
TURNS_TOLERANCE = 10.0


# Samples of one period for the check: a multiple of every k up to MAX_TURNS (840 = lcm(1..8)),
# so that a shift by T/k is a shift by whole samples.
TURNS_SAMPLES = 840


def _turns(solution) -> int:
    """How many times round the orbit ``solution`` goes in its period: the largest k ≤ MAX_TURNS
    with y(t + T/k) = y(t) to TURNS_TOLERANCE times the accuracy (per state, relative to its
    amplitude), else 1."""
    scale = np.array([solution.amplitude.get(state, 0.0) for state in solution.states], dtype=float)
    scale = np.maximum(scale, 1e-6 * float(scale.max(initial=0.0)) or 1.0)
    limit = TURNS_TOLERANCE * float(solution.stats.get("accuracy") or 1e-8)
    Y = solution(np.arange(TURNS_SAMPLES) * (solution.period / TURNS_SAMPLES)) / scale[:, None]
    for k in range(MAX_TURNS, 1, -1):
        with np.errstate(all="ignore"):
            mismatch = np.max(np.abs(np.roll(Y, -TURNS_SAMPLES // k, axis=1) - Y))
        if mismatch <= limit:
            return k
    return 1


def _check_grid(segments, step) -> None:
    if segments is not None and (isinstance(segments, bool) or not isinstance(segments, (int, np.integer)) or segments < 1):
        raise InputError(f"`segments` must be a positive integer, got {segments!r}")
    from .solvers.shooting import MAX_SEGMENTS  # the bound of every shooting grid, checked before any work

    if segments is not None and segments > MAX_SEGMENTS:
        raise InputError(f"`segments` must be at most {MAX_SEGMENTS}, got {segments}")
    if step is not None and (isinstance(step, bool) or not isinstance(step, (int, float, np.floating))
                             or not math.isfinite(step) or step <= 0):
        raise InputError(f"`step` must be a positive number of seconds, got {step!r}")


def _integral_conditions(n: int) -> LinearBC:
    """y(0) = y(1) for the n states, and the quadrature state w(0) = 0, w(1) = 0."""
    A = np.zeros((n + 2, n + 1))
    B = np.zeros((n + 2, n + 1))
    A[:n, :n] = np.eye(n)
    B[:n, :n] = -np.eye(n)
    A[n, n] = 1.0
    B[n + 1, n] = 1.0
    return LinearBC(A, B, np.zeros(n + 2))


def _conditions(model, shape, T, phase, p, u, autonomous):
    """Periodicity rows, plus the phase row for an autonomous model."""
    n = model.n_states
    eye = np.eye(n)
    if not autonomous:
        return LinearBC(eye, -eye, np.zeros(n)), None
    y_start = shape(np.zeros(1))[:, 0]
    if isinstance(phase, str) and phase == "poincare":
        direction = np.array(model.rhs_function(0.0, y_start, p, u)).reshape(-1)
        size = float(np.linalg.norm(direction))
        if not (size > 0 and math.isfinite(size)):
            raise InputError("the guess starts at an equilibrium (f = 0): no Poincaré plane; give another guess")
        row = direction / size
        note = "phase: Poincaré plane through the guess's start, orthogonal to the flow"
        value = float(row @ y_start)
    elif isinstance(phase, dict) and len(phase) == 1:
        (state, value), = phase.items()
        k = model.state_index(state)
        row = eye[k]
        value = float(value)
        note = f"phase: {model.states[k]}(0) = {value:g}"
    else:
        raise InputError(f"`phase` must be 'poincare', 'integral' or {{state: value}} (one state), got {phase!r}")
    A = np.vstack([eye, row[None, :]])
    B = np.vstack([-eye, np.zeros((1, n))])
    C = np.append(np.zeros(n), value)
    return LinearBC(A, B, C), note


def _finish(model, inner: Solution, name: str, autonomous: bool, phase_note, started) -> PeriodicSolution:
    T = float(inner.unknowns[name]) if autonomous else float(inner.params[name])
    solution = PeriodicSolution.__new__(PeriodicSolution)
    solution.__dict__.update(inner.__dict__)
    solution.model = model
    solution.period = T
    solution.t_nodes = inner.t_nodes * T
    n = model.n_states
    # The integral phase condition's quadrature state is the solver's, not the orbit's.
    solution._dense_nodes = inner.y_nodes
    solution.y_nodes = inner.y_nodes[:n]
    solution.params = {k: v for k, v in inner.params.items() if k != name and not k.startswith("phase_coef[")}
    solution.unknowns = {"period": T} if autonomous else {}
    solution.title = inner.title
    stats = dict(inner.stats)
    if phase_note:
        stats["phase"] = phase_note
    values = np.full(model.n_states, np.nan + 0j)
    logs = np.full(model.n_states, np.nan)
    trivial, verdict = -1, Verdict("inconclusive", "the orbit was not found")
    liouville = {"sum_log": None, "trace_integral": None, "difference": None}
    amplitude = {s: math.nan for s in model.states}
    period_error = None if inner.stats.get("error_per_unknown") is None else (
        float(inner.stats["error_per_unknown"][name]) if autonomous else 0.0)
    amplitude_error = {s: None for s in model.states}
    # An orbit whose discrete equations hold is measured even when its accuracy is not shown: the
    # status says so, and the errors say by how much.
    if inner.discretely_solved:
        Y = inner.y_nodes
        _, S = inner._flow.sensitivities(Y[:, :-1], inner._q)
        multipliers = floquet_multipliers(S[:n, :n, :])
        values, logs = multipliers.values, multipliers.log_abs
        trivial, verdict = orbit_verdict(multipliers)
        if not autonomous:
            trivial = -1
            verdict = _forced_verdict(values)
        trace = _trace_integral(model, solution)
        liouville = {"sum_log": float(np.sum(logs)), "trace_integral": trace, "difference": float(np.sum(logs) - trace)}
        verdict = liouville_checked(verdict, float(np.sum(logs)), trace)
        if inner.conditioning > NOT_ISOLATED_CONDITIONING:
            verdict = Verdict("inconclusive", f"the orbit is not isolated (conditioning {inner.conditioning:.2g}): "
                              "a family of periodic orbits (a center) passes through it, and this is one of them")
        amplitude = _amplitudes(solution)
        amplitude_error = _amplitude_errors(solution, amplitude, inner.stats.get("error_per_state"))
        stats["multiplier_sweeps"] = multipliers.sweeps
        stats["multipliers_converged"] = multipliers.converged
    solution.multipliers = values
    solution.log_multipliers = logs
    solution.trivial_multiplier = values[trivial] if trivial >= 0 else complex("nan")
    solution.stability = verdict.verdict
    solution.stability_reason = verdict.reason
    solution.liouville = liouville
    solution.amplitude = amplitude
    solution.period_error = period_error
    solution.amplitude_error = amplitude_error
    solution.multiplier_accuracy = {
        "trivial": float(abs(solution.trivial_multiplier - 1.0)) if trivial >= 0 else None,
        "liouville": abs(liouville["difference"]) if liouville["difference"] is not None else None}
    stats["wall_time"] = time.perf_counter() - started
    solution.stats = stats
    from .solvers.accuracy import SAFETY

    accuracy = inner.stats.get("accuracy")
    worst = max((v for v in amplitude_error.values() if v is not None), default=None)
    if solution.success and accuracy is not None and worst is not None and not SAFETY * worst <= accuracy:
        # The solve checked the nodes; the maximum between them is the amplitude's own check.
        solution.status = Status.ACCURACY_NOT_REACHED
        solution.message = solution.message.replace(Status.SOLVED.value, solution.status.value, 1)
        solution.message += (f"; limited by the amplitude: its estimated error {worst:.1e} between the nodes is above "
                             f"the accuracy {accuracy:g} (use more segments)")
    if inner.discretely_solved:
        solution.message += f"; period {T:.10g} s, {verdict.verdict} ({verdict.reason})"
        if period_error is not None:
            solution.message += f"; estimated errors: period {period_error:.1e} (relative to 1 + T)"
        if worst is not None:
            solution.message += f", amplitude {worst:.1e}"
        checks = solution.multiplier_accuracy
        if checks["trivial"] is not None:
            solution.message += f"; multipliers checked by |λ_trivial - 1| = {checks['trivial']:.1e}"
        if checks["liouville"] is not None:
            solution.message += f" and Liouville's formula to {checks['liouville']:.1e}"
    return solution


def _amplitude_errors(solution, amplitude: dict, node_errors: dict | None) -> dict:
    """Each amplitude's estimated error relative to it: the nodes' estimate (relative to the state's
    largest node value, at most the amplitude) plus the change the solve's finer flow map makes
    to the maximum from the same nodes -- the error made inside the segment the maximum lies in,
    corrected by the method's order like the nodes' estimate."""
    from .solvers.accuracy import order_of

    fine = solution._flow.__dict__.get("_refined")
    if node_errors is None or fine is None:
        return {s: None for s in amplitude}
    nodes, q, T, n = getattr(solution, "_dense_nodes", solution.y_nodes), solution._q, solution.period, \
        solution.model.n_states

    def finer(t):
        return fine.dense(nodes, q, np.clip(np.asarray(t) / T, 0.0, 1.0))[:n]

    refined = _amplitudes(solution, finer)
    p = order_of(solution._flow)
    shrink = 1.0 - 2.0 ** -p if p is not None else 1.0
    out = {}
    # A state that vanishes on the orbit (a plane's z = 0) is measured against a millionth of the
    # largest amplitude, as the nodes' estimate measures it (accuracy.state_scales): its own
    # rounding-level "amplitude" is no scale.
    floor = 1e-6 * max(amplitude.values(), default=0.0)
    for state, value in amplitude.items():
        within = abs(refined[state] - value) / shrink
        scale = max(value, floor)
        out[state] = float(node_errors[state] + within / scale) if scale > 0 else math.inf
    return out


def _forced_verdict(values: np.ndarray) -> Verdict:
    largest = float(np.max(np.abs(values)))
    if largest < 1.0 - 1e-9:
        return Verdict("stable", f"every multiplier has modulus ≤ {largest:.6g} < 1")
    if largest > 1.0 + 1e-9:
        return Verdict("unstable", f"a multiplier has modulus {largest:.6g} > 1")
    return Verdict("inconclusive", f"the largest multiplier has modulus {largest:.9g}, on the unit circle")


def _trace_integral(model, solution) -> float:
    # The orbit's parameter vector is the time-scaled model's: the model's, the period, the inputs.
    n_p, n_u = len(model.param_names), len(model.inputs)
    q = solution._q
    return trace_integral(model, solution.t_nodes, solution.y_nodes, q[:n_p], q[len(q) - n_u:])


def trace_integral(model, t_nodes, y_nodes, p_values, u_values) -> float:
    """∫ tr ∂f/∂y dt along the orbit through the nodes (Liouville's formula: it equals the sum
    of log|λ| of the multipliers): each segment integrated from its node, tightly and
    independently of the solve's integrator (CVODES at rtol = atol = 1e-12 on the state and the
    trace together), up to TRACE_GROUP segments as one system of their own, all in one mapped call."""
    t_nodes = np.asarray(t_nodes, dtype=float)
    M = len(t_nodes) - 1
    mapped, groups, size = _trace_map(model, M)
    n = model.n_states
    starts = np.vstack([np.asarray(y_nodes, dtype=float)[:, :M], np.zeros((1, M))])
    t0, dt = t_nodes[:-1], np.diff(t_nodes)
    # The last group is filled up with copies of the last segment of no length: they stay where they
    # start (their trace integral is 0) at a state where the model is finite.
    pad = groups * size - M
    starts = np.hstack([starts, np.repeat(starts[:, -1:], pad, axis=1)])
    t0 = np.concatenate([t0, np.full(pad, t0[-1])])
    dt = np.concatenate([dt, np.zeros(pad)])
    x0 = starts.T.reshape(groups, size * (n + 1)).T  # a group's segments one after the other
    shared = np.concatenate([np.asarray(p_values, dtype=float).reshape(-1), np.asarray(u_values, dtype=float).reshape(-1)])
    params = np.vstack([np.tile(shared.reshape(-1, 1), (1, groups)), t0.reshape(groups, size).T, dt.reshape(groups, size).T])
    from .integrators import _native_stderr_silenced

    try:
        with _native_stderr_silenced():
            ends = np.array(mapped(x0, params))
    except RuntimeError:  # CVODES gave up on a segment (the orbit is not one of the model)
        return math.nan
    total = float(np.sum(ends.T.reshape(groups * size, n + 1)[:M, n]))
    return total if math.isfinite(total) else math.nan


# Segments whose trace integrals CVODES integrates as one system.  One call per segment cost more in
# setting CVODES up than in its steps: 20 segments of a van der Pol or Brusselator orbit took 18 ms
# one by one, 2-5 ms together (at μ = 100, 42 and 22 ms), the integrals as accurate (within 2e-9
# of rtol = 1e-14 values up to μ = 10).  The steps are then the hardest segment's for all of them,
# which bounds how many are worth grouping.
TRACE_GROUP = 32


def _trace_map(model, segments: int):
    """(the augmented flow (y, ∫ tr J) over groups of segments, each of length dt from t0, mapped
    over the groups; the number of groups; the segments per group)."""
    cache = model.__dict__.setdefault("_trace_maps", {})
    if segments in cache:
        return cache[segments]
    groups = -(-segments // TRACE_GROUP)
    size = -(-segments // groups)
    n = model.n_states
    n_p, n_u = len(model.param_names), len(model.inputs)
    y = ca.SX.sym("y", n + 1)
    tau = ca.SX.sym("tau")
    p, u = ca.SX.sym("p", n_p), ca.SX.sym("u", n_u)
    t0, dt = ca.SX.sym("t0"), ca.SX.sym("dt")
    time_ = t0 + dt * tau
    f = ca.substitute([model.f], [model.t, model.y, model.p, model.u], [time_, y[:n], p, u])[0]
    trace = ca.substitute([ca.trace(ca.jacobian(model.f, model.y))], [model.t, model.y, model.p, model.u],
                          [time_, y[:n], p, u])[0]
    rate = ca.Function("liouville_rate", [y, tau, p, u, t0, dt], [dt * ca.vertcat(f, trace)])
    ys = ca.SX.sym("ys", size * (n + 1))
    t0s, dts = ca.SX.sym("t0s", size), ca.SX.sym("dts", size)
    ode = ca.vertcat(*[rate(ys[i * (n + 1):(i + 1) * (n + 1)], tau, p, u, t0s[i], dts[i]) for i in range(size)])
    dae = {"x": ys, "p": ca.vertcat(p, u, t0s, dts), "t": tau, "ode": ode}
    # Adams: half BDF's time on van der Pol from mu = 1 to 10 (the relaxation cycle included), the
    # same integral to 1e-13.
    options = {"abstol": 1e-12, "reltol": 1e-12, "max_num_steps": 100000, "linear_multistep_method": "adams"}
    integrator = ca.integrator("liouville_trace", "cvodes", dae, 0.0, 1.0, options)
    x0, q = ca.MX.sym("x0", size * (n + 1)), ca.MX.sym("q", n_p + n_u + 2 * size)
    group = ca.Function("liouville_group", [x0, q], [integrator(x0=x0, p=q)["xf"]])
    cache[segments] = (group.map(groups), groups, size)
    return cache[segments]


def _amplitudes(solution, evaluate=None) -> dict:
    """The orbit's amplitudes, on its own trajectory or on ``evaluate(t)`` (another flow's)."""
    return refined_amplitudes(evaluate or solution, solution.period, solution.states,
                              max(4001, 40 * (len(solution.t_nodes) - 1) + 1))


def refined_amplitudes(evaluate, T: float, states, samples: int, values=None) -> dict:
    """Largest |state| over one period of ``evaluate(t) -> (n, len(t))`` (see refined_extremes)."""
    return {state: max(-low, high) for state, (low, high) in refined_extremes(evaluate, T, states, samples,
                                                                             values).items()}


def refined_extremes(evaluate, T: float, states, samples: int, values=None) -> dict:
    """(smallest, largest) value of each state over one period of ``evaluate(t) -> (n, len(t))``:
    the extreme samples of a uniform grid, each refined by parabolas through three points about
    it, the spacing a tenth at each round (the vertex's error goes as the spacing squared, and the
    sampling error of the extremum, quadratic in the spacing, is removed).  All extremes are
    refined together, one evaluation a round.  ``values``: the grid's samples when the caller has
    them already."""
    t = np.linspace(0.0, T, samples)
    values = np.asarray(evaluate(t) if values is None else values)
    n = len(states)
    signs = np.repeat([[-1.0, 1.0]], n, axis=0).reshape(-1)  # the minimum, then the maximum, of each state
    rows = np.repeat(np.arange(n), 2)
    picked = signs[:, None] * values[rows]
    at = t[np.argmax(picked, axis=1)]
    best = np.max(picked, axis=1)
    h = t[1] - t[0]
    for _ in range(4):
        stencil = np.concatenate([at - h, at, at + h])
        seen = np.tile(signs, 3) * np.asarray(evaluate(stencil))[np.tile(rows, 3), np.arange(3 * rows.size)]
        left, middle, right = seen.reshape(3, -1)
        best = np.maximum(best, np.max(seen.reshape(3, -1), axis=0))
        curvature = left - 2.0 * middle + right
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = np.where(curvature < 0.0, 0.5 * h * (left - right) / curvature, 0.0)
        # A flat state (an orbit shrunk to a point) has no interior extremum: it stays at its sample.
        at = at + np.clip(np.nan_to_num(shift), -h, h)
        h /= 10.0
    best = np.maximum(best, signs * np.asarray(evaluate(at))[rows, np.arange(rows.size)])
    extremes = (signs * best).reshape(n, 2)
    return {state: (float(low), float(high)) for state, (low, high) in zip(states, extremes)}


# -- guesses -------------------------------------------------------------------------------------
def _orbit_guess(model, guess, p, u, period, phase, transient, deadline=None):
    """(shape(τ) -> (n, len(τ)) node states on τ ∈ [0, 1], period guess)."""
    n = model.n_states
    if isinstance(guess, PeriodicSolution):
        T = float(period or guess.period)
        start = _phase_start(guess, model, guess.period, phase)
        return (lambda tau: guess(start + np.asarray(tau) * guess.period)), T
    from .solvers.stored import StoredGuess, is_dataframe

    if isinstance(guess, (str, os.PathLike)) or is_dataframe(guess):
        guess = StoredGuess(guess, model, label="`guess`")
    if isinstance(guess, StoredGuess):
        # A trajectory over one period (an orbit's saved trajectory.csv) or several (a simulation):
        # the period guess is where it repeats, and Newton starts from its states, with no
        # simulation (so an unstable orbit too).
        T = float(period) if period is not None else trajectory_period(guess)
        trajectory, span = guess, guess.span
        loop = min(T, span)
        offset = _phase_start(lambda t: trajectory(trajectory.t[0] + t), model, loop, phase)

        def along(tau):
            s = offset + np.asarray(tau) * T
            # Past the trajectory's end (a point phase condition starts inside it): round the orbit again.
            return trajectory(trajectory.t[0] + np.where(s > span, s - loop, s))
        return along, T
    if isinstance(guess, tuple) and len(guess) == 2 and callable(guess[0]):
        function, T = guess
        if not (isinstance(T, (int, float)) and math.isfinite(T) and T > 0):
            raise InputError(f"the guess's period must be a positive number, got {T!r}")

        def shape(tau):
            values = np.asarray(function(np.asarray(tau) * T), dtype=float)
            if values.shape != (n, np.size(tau)):
                raise InputError(f"guess function must return shape ({n}, len(t)), got {values.shape}")
            return values
        return shape, float(period or T)
    if guess is None:
        y0 = np.full(n, 0.1)
    else:
        try:
            y0 = np.asarray(guess, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise InputError("`guess` must be None, a state vector, a PeriodicSolution, (function, period) or a "
                             f"trajectory (a DataFrame or CSV file), got {type(guess).__name__}") from None
        if y0.shape != (n,) or not np.all(np.isfinite(y0)):
            raise InputError(f"a start state for the simulated guess must have {n} finite entries, got {np.size(y0)}")
    if period is not None and not is_autonomous(model):
        return _forced_guess(model, y0, p, u, float(period), transient)
    dense, t_start, T = simulated_orbit(model, y0, p, u, transient=transient, phase=phase, deadline=deadline)
    return (lambda tau: dense(t_start + np.asarray(tau) * T)), float(period or T)


def trajectory_period(trajectory) -> float:
    """The period a trajectory guess (StoredGuess) shows: its span when it covers about one period
    (an orbit's saved trajectory.csv), else the shortest shift after which it repeats to
    TRAJECTORY_REPEAT of its range -- a simulation over several periods, whose span is a multiple of
    the period (or none).  The shifts tried are the spacings of the up-crossings of the middle of its
    widest state's range, so a period-doubled orbit's two loops are not taken for one."""
    t, values = trajectory.t, trajectory.values
    ranges = np.ptp(values, axis=1)
    widest = float(ranges.max(initial=0.0))
    span = trajectory.span
    if not widest > 0:
        return span
    k = int(np.argmax(ranges))
    crossings = _upward_crossings(t, values[k] - 0.5 * (values[k].max() + values[k].min()))
    for shift in crossings[1:] - crossings[0]:
        if shift > span / 1.5:
            break
        s = np.linspace(t[0], t[-1] - shift, 400)
        if float(np.max(np.abs(trajectory(s + shift) - trajectory(s)))) <= TRAJECTORY_REPEAT * widest:
            return float(shift)
    return span


# How closely a trajectory guess must repeat (of its largest range) for the shift to be its period.
TRAJECTORY_REPEAT = 0.02


def _phase_start(orbit, model, T, phase):
    """Time in [0, T] on a known orbit (``orbit(t)`` -> states) where the point phase condition
    holds (0 for the Poincaré plane)."""
    if not isinstance(phase, dict):
        return 0.0
    (state, value), = phase.items()
    k = model.state_index(state)
    t = np.linspace(0.0, T, 4001)
    x = orbit(t)[k] - value
    crossings = _upward_crossings(t, x)
    if crossings.size == 0:
        raise InputError(f"the phase condition {state} = {value:g} is never met on the guess orbit "
                         f"(its range is [{x.min() + value:.4g}, {x.max() + value:.4g}])")
    return float(crossings[0])


def _upward_crossings(t, x) -> np.ndarray:
    """Times where the samples ``x(t)`` pass 0 upward, interpolated linearly between samples."""
    up = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    return t[up] - x[up] * (t[up + 1] - t[up]) / (x[up + 1] - x[up])


def _ivp_functions(model, p, u):
    from ._numeric_call import NumericCall

    # The simulations call these once per step: on buffers, not through CasADi's DM conversion
    # (about 120 µs a call, most of the time of finding an orbit).
    f = NumericCall(ca.Function("ivp_rhs", [model.t, model.y], [model.rhs_function(model.t, model.y, p, u)]))
    jac = NumericCall(ca.Function("ivp_jacobian", [model.t, model.y],
                                  [ca.jacobian(model.rhs_function(model.t, model.y, p, u), model.y)]))
    return (lambda t, y: f(t, y)[0].reshape(-1)), (lambda t, y: jac(t, y)[0])


class _SampledStretch:
    """A stretch of simulation by CVODES (Adams, inside CasADi: no Python call per step, about a
    tenth of LSODA's time through scipy), shaped like solve_ivp's result for the crossings: ``t``,
    ``y`` and a dense ``sol`` -- a cubic Hermite interpolant of samples of the stretch's second half,
    which is all the crossings read.  The samples are refined until the interpolant is within
    HERMITE_ACCURACY (relative to the largest range) of the samples it leaves out: its crossing
    times are then within about HERMITE_ACCURACY·T/π, a tenth of the crossings' 1e-6 agreement."""

    HERMITE_ACCURACY = 1e-7
    SAMPLES_PER_SCALE = 256
    MAX_VALUES = 4_000_000  # samples × states kept: beyond, the stretch is LSODA's

    def __init__(self, model, p, u, t0, length, y0, scale, samples_per_scale=None):
        from scipy.interpolate import CubicHermiteSpline

        n = model.n_states
        per_scale = samples_per_scale or self.SAMPLES_PER_SCALE
        fine = max(64, int(math.ceil(0.5 * length / scale * per_scale)))
        if fine * n > self.MAX_VALUES:
            raise _NotSampled("too many samples")
        # The first half at 8 samples per time scale keeps CVODES's steps per output bounded.
        coarse = max(8, int(math.ceil(0.5 * length / scale * 8)))
        grid = np.concatenate([np.linspace(0.0, 0.5, coarse + 1)[1:], np.linspace(0.5, 1.0, fine + 1)[1:]])
        y, tau, start, span = ca.SX.sym("y", n), ca.SX.sym("tau"), ca.SX.sym("t0"), ca.SX.sym("dt")
        dae = {"x": y, "p": ca.vertcat(start, span), "t": tau,
               "ode": span * model.rhs_function(start + span * tau, y, p, u)}
        options = {"abstol": 1e-12, "reltol": 1e-10, "linear_multistep_method": "adams", "max_num_steps": 100000,
                   "show_eval_warnings": False}
        from .integrators import _native_stderr_silenced

        try:
            with _native_stderr_silenced():
                states = np.array(ca.integrator("orbit_guess_simulation", "cvodes", dae, 0.0, grid, options)(
                    x0=np.asarray(y0, dtype=float), p=ca.vertcat(t0, length))["xf"])
        except RuntimeError as error:
            raise _Failed(_failure(dae, options, t0, length, y0, str(error))) from None
        if not np.all(np.isfinite(states)):
            raise _Failed(_failure(dae, options, t0, length, y0, "a state is not finite"))
        t = t0 + length * grid[coarse - 1:]
        Y = states[:, coarse - 1:]
        rhs = ca.Function("orbit_guess_rhs", [model.t, model.y], [model.rhs_function(model.t, model.y, p, u)])
        F = np.array(rhs.map(t.size)(t, Y))
        half = CubicHermiteSpline(t[::2], Y[:, ::2], F[:, ::2], axis=1)
        missed = float(np.max(np.abs(half(t[1::2]) - Y[:, 1::2]), initial=0.0))
        # Halving the spacing divides a cubic Hermite interpolant's error by 16.
        target = self.HERMITE_ACCURACY * (1.0 + float(np.max(np.ptp(Y, axis=1))))
        if missed / 16.0 > target:
            # The error goes as the spacing to the fourth: the density that meets the target, and some.
            raise _TooCoarse(per_scale * 2 ** math.ceil(math.log2(1.3 * (missed / 16.0 / target) ** 0.25)))
        self.t = np.concatenate([[t0], t])
        self.y = np.hstack([np.asarray(y0, dtype=float).reshape(-1, 1), Y])
        self.sol = CubicHermiteSpline(t, Y, F, axis=1)
        self.success, self.message, self.sampled = True, "", True


class _NotSampled(Exception):
    """The stretch's samples would be too many: LSODA simulates it."""


class _Failed(Exception):
    """CVODES gave up on the stretch; ``args[0]``: where and why, shaped like solve_ivp's failure."""


# What CVODES's return codes mean for a simulation (its documentation's wording, shortened).
_CVODES_FAILURES = {"CV_TOO_MUCH_WORK": "too many steps: the motion blows up or becomes very stiff there",
                    "CV_ERR_FAILURE": "the error test failed repeatedly: the motion blows up or is not smooth there",
                    "CV_CONV_FAILURE": "the corrector failed to converge repeatedly"}


def _failure(dae, options, t0, length, y0, message):
    """Where a simulation CVODES gave up on fails, by bisection on the length of its stretch (the
    failing call returns no states): a solve_ivp-like failed result at the last time reached."""
    import re
    from types import SimpleNamespace

    from .integrators import _native_stderr_silenced

    # Few steps a probe: a blow-up's last steps overflow the right-hand side, and CVODES retries
    # each of them with a smaller step up to its step limit, printing a warning every time.
    end = ca.integrator("orbit_guess_probe", "cvodes", dae, 0.0, 1.0,
                        {**options, "max_num_steps": 5000, "show_eval_warnings": False})
    y0 = np.asarray(y0, dtype=float)
    good, bad, state = 0.0, float(length), y0
    with _native_stderr_silenced():
        for _ in range(40):
            if bad - good <= 1e-6 * (1.0 + abs(t0) + bad):
                break
            middle = 0.5 * (good + bad)
            try:
                reached = np.array(end(x0=y0, p=ca.vertcat(t0, middle))["xf"]).reshape(-1)
            except RuntimeError:
                reached = None
            if reached is not None and np.all(np.isfinite(reached)):
                good, state = middle, reached
            else:
                bad = middle
    code = re.search(r'CVode returned "(\w+)"', message)
    what = f"CVODES: {code.group(1)}, {_CVODES_FAILURES.get(code.group(1), 'see its documentation')}" if code \
        else f"CVODES: {message}"
    return SimpleNamespace(success=False, t=np.array([t0, t0 + good]), y=np.column_stack([y0, state]), message=what)


class _TooCoarse(Exception):
    """The samples are too sparse for the interpolant; ``args[0]``: the density that should do."""


def _simulated_stretch(model, p, u, t0, length, y0, scale, rhs_and_jacobian, density):
    """One stretch of simulation from y0 at t0: CVODES sampled (_SampledStretch), or scipy's LSODA
    when its samples would be too many or are still too coarse.  Where CVODES gives up, a failed
    result says where (LSODA could spin for minutes on the same blow-up).  ``density`` (a
    dict) carries the samples per time scale found sufficient on to the next stretch."""
    for _ in range(3):
        try:
            return _SampledStretch(model, p, u, t0, length, y0, scale, density.get("per_scale"))
        except _TooCoarse as coarse:
            density["per_scale"] = coarse.args[0]
        except _Failed as failed:
            return failed.args[0]
        except _NotSampled:
            break
    from scipy.integrate import solve_ivp

    rhs, jac = rhs_and_jacobian()
    return solve_ivp(rhs, (t0, t0 + length), y0, method="LSODA", jac=jac, rtol=1e-10, atol=1e-12, dense_output=True)


def _time_scale(model, y0, p, u) -> float:
    """A time scale of the dynamics: one period of the fastest linearized oscillation at y0."""
    try:
        eig = np.linalg.eigvals(model.jacobian(0.0, y0, p, u))
    except np.linalg.LinAlgError:
        return 1.0
    size = float(np.max(np.abs(eig))) if eig.size else 0.0
    return 2 * math.pi / size if size > 0 and math.isfinite(size) else 1.0


def _state_text(y) -> str:
    return "(" + ", ".join(f"{float(v):.6g}" for v in np.asarray(y).reshape(-1)) + ")"


def simulated_orbit(model, y0, p, u, *, transient=None, phase=None, max_scale_multiple: float = 5000.0,
                    deadline: float | None = None):
    """Simulate from y0 until the motion repeats; (dense(t), start time, period).  No longer
    stretch of simulation starts past ``deadline`` (a ``time.perf_counter()`` value).

    The state with the largest range over the last stretch defines the crossings (upward through
    the middle of its range, or through the phase condition's value); the period is the spacing
    of the last crossings, accepted when three successive spacings and the ranges agree to 1e-6.
    """
    functions, density = functools.cache(lambda: _ivp_functions(model, p, u)), {}
    scale = _time_scale(model, y0, p, u)
    length = float(transient) if transient is not None else 50.0 * scale
    limit = max(length, max_scale_multiple * scale) if transient is None else length * 1.0001
    t0, y = 0.0, np.asarray(y0, dtype=float)
    while True:
        result = _simulated_stretch(model, p, u, t0, length, y, scale, functions, density)
        if not result.success or not np.all(np.isfinite(result.y)):
            raise NotFoundError(f"the simulation for the orbit guess failed at t = {result.t[-1]:.4g} s "
                             f"({result.message}); give a guess closer to the orbit")
        found = _crossings(result, phase, model)
        if found is not None:
            return found
        end = result.y[:, -1]
        if float(np.max(np.abs(end))) > 1e8 * (1.0 + float(np.max(np.abs(y0)))):
            raise NotFoundError(f"no periodic orbit found by simulation: the motion from {_state_text(y0)} grows "
                             f"without bound (|y| = {np.max(np.abs(end)):.3g} at t = {result.t[-1]:.4g} s); an "
                             f"unstable orbit needs a guess that is not simulated: a trajectory over one period "
                             f"(a CSV file or DataFrame with t and the states), (function of t, period) or a "
                             f"PeriodicSolution")
        if t0 + length >= limit:
            spread = float(np.ptp(result.y[:, result.t >= result.t[-1] - length / 2], axis=1).max())
            what = "decays to an equilibrium" if spread < 1e-8 * (1.0 + float(np.max(np.abs(end)))) else "has not settled"
            raise NotFoundError(f"no periodic orbit found by simulation up to t = {result.t[-1]:.4g} s: the motion from "
                             f"{_state_text(y0)} {what}. A simulation finds stable orbits only: for an unstable one "
                                f"give a trajectory over one period (a CSV file or DataFrame with t and the states), "
                                f"(function of t, period) or a PeriodicSolution as the guess (Newton from there, no "
                                f"simulation), or follow it by continuation from a Hopf point (hopf_orbit) or a "
                                f"stable orbit")
        if expired(deadline):
            raise NotFoundError(f"no periodic orbit found by simulation up to t = {result.t[-1]:.4g} s: the time limit "
                                f"was reached before the motion from {_state_text(y0)} settled; allow more time or "
                                "give a start state near the orbit")
        t0, y = result.t[-1], end
        length *= 2.0


def _crossings(result, phase, model):
    """(dense, start, period) once the motion repeats, else None.  The period is measured on the
    state with the largest range; a point phase condition then picks the start where its state
    crosses its value upward (NotFoundError when the settled orbit never reaches that value)."""
    from scipy.optimize import brentq

    t, Y = result.t, result.y
    keep = t >= t[0] + 0.5 * (t[-1] - t[0])
    ranges = np.ptp(Y[:, keep], axis=1)
    k = int(np.argmax(ranges))
    level = 0.5 * (Y[k, keep].max() + Y[k, keep].min())
    if ranges[k] <= 1e-10 * (1.0 + np.max(np.abs(Y[:, -1]))):
        return None
    # A sampled stretch's samples resolve the motion already (its interpolant is checked on them);
    # LSODA's steps are 20 times subdivided.
    if getattr(result, "sampled", False):
        tt = t[keep]
    else:
        tt = np.linspace(t[keep][0], t[-1], max(20000, 20 * int(keep.sum())))
    x = result.sol(tt)[k] - level
    up = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    if up.size < 5:
        return None
    times = np.array([brentq(lambda s: result.sol(s)[k] - level, tt[j], tt[j + 1], xtol=1e-13) for j in up[-5:]])
    spacing = np.diff(times)
    if np.ptp(spacing[-3:]) > 1e-6 * spacing[-1]:
        return None
    T = float(spacing[-1])
    # The ranges over the last two periods must agree too (a slowly growing envelope has steady crossings).
    last = result.sol(np.linspace(times[-3], times[-2], 2000))
    previous = result.sol(np.linspace(times[-2], times[-1], 2000))
    if np.max(np.abs(np.ptp(last, axis=1) - np.ptp(previous, axis=1))) > 1e-6 * (1.0 + np.max(np.ptp(last, axis=1))):
        return None
    start = float(times[-2])
    if isinstance(phase, dict):
        (state, value), = phase.items()
        i = model.state_index(state)
        # One period earlier than the measured start, so that start + T stays inside the simulation.
        grid = np.linspace(times[-3], times[-3] + T, 4001)
        xi = result.sol(grid)[i] - float(value)
        up = np.nonzero((xi[:-1] < 0) & (xi[1:] >= 0))[0]
        if up.size == 0:
            raise NotFoundError(f"the phase condition {state} = {value:g} is never met on the orbit found by simulation "
                                f"({state} ranges over [{xi.min() + value:.6g}, {xi.max() + value:.6g}]); choose a "
                                "value inside that range")
        j = up[0]
        start = float(brentq(lambda s: result.sol(s)[i] - float(value), grid[j], grid[j + 1], xtol=1e-13))
    return result.sol, start, T


def _forced_guess(model, y0, p, u, T, transient):
    """The response to a forcing of period T after a transient: the state after it, sampled over
    one forcing period."""
    settle = T * math.ceil((transient if transient is not None else 50.0 * T) / T)
    y0 = np.asarray(y0, dtype=float)
    # The stretch's second half, the one sampled densely, holds the last forcing period.
    result = _simulated_stretch(model, p, u, 0.0, settle + T, y0, min(T, _time_scale(model, y0, p, u)),
                                functools.cache(lambda: _ivp_functions(model, p, u)), {})
    if not result.success or not np.all(np.isfinite(result.y)):
        raise InputError(f"the simulation for the orbit guess failed ({result.message}); give a guess")
    return (lambda tau: result.sol(settle + np.asarray(tau) * T)), T


def hopf_orbit(model: Model, hopf: dict, param: str, *, params=None, inputs=None, amplitude: float | None = None,
               segments: int | None = None, integrator: str | None = None, step: float | None = None, rtol=None,
               atol=None, tol: float = 1e-9, accuracy: float | None = None, max_iter: int = 50, jit: bool = False,
               throw: bool = True, verbose: int = 0) -> PeriodicSolution:
    """The small periodic orbit born at a Hopf point, to start its branch.

    From the Hopf event of an equilibrium continuation (``y``, ``omega``, ``eigenvector`` and the
    parameter value), the orbit ``y_H + ε·Re(v·e^{iωt})`` is the guess, and the parameter becomes
    an unknown fixed by the amplitude condition ``⟨y(0) - y_H, Re v⟩ = ε·|Re v|²`` (with the phase
    plane through y_H orthogonal to Im v): the solve finds on which side of the Hopf point, and
    how far, the orbit of that amplitude exists -- sub- or supercritical alike.

    Parameters
    ----------
    hopf : dict
        An event of kind ``"hopf"`` from :func:`casbvp.continuation` on a Model.
    param : str
        The parameter that was continued.
    amplitude : float, optional
        ε, by default 1e-2·(1 + |y_H|).
    accuracy, integrator, step
        As in :func:`periodic`: the orbit's error is controlled to ``accuracy`` (default 1e-8).
    """
    from .solvers import solve

    started = time.perf_counter()
    if not (isinstance(hopf, dict) and hopf.get("kind") == "hopf"):
        raise InputError("`hopf` must be a Hopf event (a dict with kind 'hopf') from casbvp.continuation")
    if param not in model.param_names:
        raise InputError(f"unknown parameter {param!r}; expected one of: {', '.join(model.param_names)}")
    if param not in hopf:
        raise InputError(f"the Hopf event is not one of parameter {param!r} (it has {[k for k in hopf if '[' in k or k not in ('kind', 'y', 'omega', 'period', 'eigenvector', 'detail', 'index', 'real_part')]})")
    y_h = np.asarray(hopf["y"], dtype=float)
    omega = float(hopf["omega"])
    v = np.array([complex(re, im) for re, im in hopf["eigenvector"]])
    # Rotate the eigenvector's phase so that Re v ⟂ Im v with |Re v| ≥ |Im v|.
    a, b = v.real, v.imag
    phi = 0.5 * math.atan2(-2.0 * float(a @ b), float(a @ a - b @ b))
    v = v * np.exp(1j * phi)
    if np.linalg.norm(v.imag) > np.linalg.norm(v.real):
        v = v * 1j
    v = v / np.linalg.norm(v.real)
    _check_grid(segments, step)
    eps = float(amplitude) if amplitude is not None else 1e-2 * (1.0 + float(np.linalg.norm(y_h)))
    if not (math.isfinite(eps) and eps > 0):
        raise InputError(f"`amplitude` must be a positive number, got {amplitude!r}")
    T0 = 2 * math.pi / omega
    base = dict(zip(model.param_names, model.param_values(params).tolist()))
    base.pop(param)
    scaled = time_scaled(model)
    name = period_name(model)
    states, names = scaled.states, scaled.param_names
    re_v, im_v = v.real, v.imag / max(float(np.linalg.norm(v.imag)), 1e-300)

    def g(ya, yb, p):
        offset = ya.vector - ca.DM(y_h)
        return ca.vertcat(ya.vector - yb.vector, ca.dot(ca.DM(im_v), offset), ca.dot(ca.DM(re_v), offset) - eps)

    del states, names
    from .bc import NonlinearBC

    bvp = BVP(scaled, (0.0, 1.0), NonlinearBC(g), params=base, unknowns={name: T0, param: float(hopf[param])},
              inputs=inputs, title=f"{model.name}: periodic orbit from the Hopf point at {param} = {hopf[param]:.6g}")
    if segments is None:
        segments = MIN_ORBIT_SEGMENTS
    step_tau = None
    if step is not None:
        per_segment = max(1, round(1.0 / (segments * float(step) / T0)))
        step_tau = 1.0 / (segments * per_segment)
    tau = np.linspace(0.0, 1.0, segments + 1)
    guess = y_h[:, None] + eps * (np.outer(v.real, np.cos(2 * math.pi * tau)) - np.outer(v.imag, np.sin(2 * math.pi * tau)))
    inner = solve(bvp, "newton", segments=segments, integrator=integrator, step=step_tau, rtol=rtol, atol=atol, tol=tol,
                  accuracy=accuracy, max_iter=max_iter, guess=guess, jit=jit, throw=False, verbose=verbose,
                  fallback=None)
    solution = _finish(model, inner, name, True, f"phase: plane through the Hopf equilibrium orthogonal to Im v; "
                       f"amplitude ⟨y(0) - y_H, Re v⟩ = {eps:g}", started)
    if throw and not solution.success:
        raise SolveError(solution)
    return solution
