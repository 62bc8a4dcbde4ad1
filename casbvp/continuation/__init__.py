"""Continuation: branches of equilibria, periodic orbits, forced responses and BVP solutions in one
parameter, their special points, branch switching, and curves of special points in two parameters.

The package, by layer (each module imports only the ones above it and casbvp's lower layers --
models, conditions, stability, the shooting transcription, the error estimate, the orbit helpers of
``periodic`` -- at import time):

* ``engine``: pseudo-arclength (Keller) and natural-parameter steps, step control, the error
  control of every point, the events and their location;
* ``families``: what is followed (equilibria, BVP solutions, orbits, forced responses): F(x) = 0
  with λ last, its Jacobian, test functions and what a point reports;
* ``curves``: Hopf and fold curves of equilibria, and curves of cyclic folds, period doublings and
  Neimark-Sacker points of orbits, in two parameters;
* ``switching``: the other branch through a branch point or a period doubling;
* ``persistence``: the branch on disk, to resume from;
* this module: :func:`continuation`, the entry point.

Only two calls cross upwards, at run time: the entry point solves a BVP's first point with
:func:`casbvp.solve`, and solve's fallback follows a homotopy with :func:`continuation`.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from .._time_limit import deadline_of
from ..errors import InputError, NotFoundError
from ..models.ode import Model
from ..problem import BVP
from ..periodic import is_autonomous, PeriodicSolution
from ..solvers.accuracy import DEFAULT_ACCURACY
from ..stability import equilibrium
from .curves import FoldCurveFamily, HopfCurveFamily
from .engine import Engine, Settings
from .families import (HOMOTOPIES, LIOUVILLE_MAX_STATES, BVPFamily, EquilibriumFamily, ForcedFamily, PeriodicFamily,
                       _param_index, _ShootingFamily, forcing_period_rule, homotopy_model)
from .persistence import _load_state, _save_state, _write_events
from .switching import _switched


__all__ = ["continuation", "Engine", "Settings", "EquilibriumFamily", "BVPFamily", "PeriodicFamily", "ForcedFamily",
           "HopfCurveFamily", "FoldCurveFamily", "HOMOTOPIES", "LIOUVILLE_MAX_STATES", "forcing_period_rule",
           "homotopy_model"]


# -- the public entry point ---------------------------------------------------------------------------
def continuation(problem, param: str, *, to: float, guess=None, arclength: bool = True, ds: float | None = None,
                 ds_min: float | None = None, ds_max: float | None = None, max_steps: int = 200,
                 segments=None, integrator: str | None = None, step=None, rtol=None, atol=None, tol: float = 1e-9,
                 params=None, inputs=None, jit: bool = False, progress: bool = False, out=None,
                 resume: bool = False, deadline: float | None = None, grow: bool = False, window=None,
                 phase: str | None = None, mirror: float | None = None, accuracy: float | None = None,
                 estimate_error: bool = True, at=None, start=None, switch=None, time_limit: float | None = None,
                 max_refinement: float | None = None):
    """Follow a branch of solutions in one parameter from its current value to ``to``.

    Parameters
    ----------
    problem : Model, PeriodicSolution or BVP
        A Model: its equilibria (from ``guess``, default the origin), with Hopf detection; a
        PeriodicSolution: the orbit's family; a BVP: its solutions.
    param : str
        A model parameter (``"mu"``, ``"beta[1]"``); for a BVP also a boundary value that a linear
        condition fixes (``"v1(b)"``, ``"x2(a)"``), ``"homotopy:bc"`` (the
        conditions' values C → s·C, s from 0, where y ≡ 0 solves the s = 0 problem) or
        ``"homotopy:nonlinear"`` (nonlinear terms scaled by s from the linear problem, s = 0).
    to : float
        Target value of the parameter.
    guess
        Equilibria: a state vector; BVPs: anything :func:`casbvp.solve` takes as a guess for the
        starting problem (default: solve it from zeros, or y ≡ 0 for a homotopy's s = 0).
    arclength : bool
        Pseudo-arclength (passes folds) or natural-parameter steps (stop at a fold).
    ds, ds_min, ds_max : float
        Step sizes: in λ for natural continuation, in the scaled arclength otherwise.
    max_steps : int
    out : path, optional
        Directory: ``branch.csv`` and ``branch-state.npz`` (the last point, for ``resume``) are
        rewritten atomically after every point.
    resume : bool
        Continue from ``out``'s last point instead of starting again.
    deadline : float, optional
        ``time.perf_counter()`` value after which no new step is started: a wall-clock limit the
        caller sets (``max_steps`` is the budget that does not depend on the machine's speed).
    time_limit : float, optional
        The same in seconds from the call (the earlier of the two applies); the branch computed
        until then is kept (and saved in ``out``, so ``resume`` continues it).
    grow : bool
        Start in the direction in which the solution grows rather than towards ``to`` (for the
        small orbit born at a Hopf point, which exists on one side only).
    window : (float, float), optional
        Stop when the parameter leaves this range.
    mirror : float, optional
        A second value that ends the branch (``stop`` is then "mirror target reached"): for a problem
        symmetric under (y, λ) → (−y, −λ), a solution at λ = −to is (negated) one at to.
    phase : {"poincare", "integral"}, optional
        Phase condition of a periodic branch, renewed at every point (default: the orbit's own
        if it was solved with the integral condition, else the Poincaré plane).
    accuracy : float, optional
        The global error every point of a BVP or orbit branch must meet (default 1e-8; see
        docs/accuracy.md): each point's error is estimated and the step refined (or lengthened)
        along the branch; a branch whose point cannot meet it stops there and says why
        (``limit`` "accuracy").  A ``step`` (CVODES: ``rtol``/``atol``) given is kept as given.
        Equilibria have no discretization: they are solved to ``tol``.
    estimate_error : bool
        False: points satisfy the discrete equations only, with the given or default step (a
        path to a guess, not an answer).
    start : dict, optional
        With ``param`` two names ``(vary, free)``: a Hopf or fold event of an equilibrium
        continuation of ``problem`` (a Model), whose curve in the two parameters is followed as
        ``vary`` goes to ``to`` (the stability boundary itself).  Codimension-two points on it are
        events: Bautin (l₁ changes sign), Bogdanov-Takens, zero-Hopf; cusp on a fold curve.  With
        ``problem`` a PeriodicSolution: a fold (cyclic fold), period-doubling or Neimark-Sacker
        (torus) event of its branch, whose curve of orbits is followed the same way, every point
        to ``accuracy``; a Neimark-Sacker curve's rows carry κ = cos θ, θ and θ/2π of the
        multipliers e^(±iθ), and it ends at a 1:1 or 1:2 resonance (κ = ±1), past 1:3 and 1:4.
    switch : dict, optional
        A ``branch_point`` event (of equilibria: ``problem`` the Model; of orbits: a
        PeriodicSolution of that branch) or a ``period_doubling`` event: follow the other branch
        through it (at a period doubling, the orbit of twice the period) towards ``to``.
    max_refinement : float, optional
        The most the accuracy control may multiply the steps per segment of the branch's first
        (fixed-step) discretization by; a branch that needs more stops there with ``limit``
        "accuracy" (default: none below the total step limit).  It bounds the cost of a branch that
        runs into solutions the first step is far from resolving, as on a path to nowhere.
    at : sequence of float, optional
        Parameter values to land on exactly on the way (every time the branch passes one: on
        both sides of a fold, as often as it crosses), marked in the ``label`` column.

    Returns
    -------
    pandas.DataFrame
        One row per point (``attrs``: ``events``, ``stop``, ``kind``, ``param``, ``steps`` -- the
        steps attempted, accepted or not --, and ``limit``: ``"steps"`` when ``max_steps``, ``"time"``
        when ``deadline`` ended the run, else None).
    """
    import pandas as pd

    started = time.perf_counter()
    deadline = deadline_of(time_limit, deadline, started)
    if isinstance(param, (list, tuple)) and len(param) == 2 and all(isinstance(p, str) for p in param):
        param = tuple(param)
        if param[0] == param[1]:
            raise InputError(f"a two-parameter curve needs two different parameters, got {param[0]!r} twice")
    elif not isinstance(param, str):
        raise InputError(f"`param` must be a parameter name (or two, for a curve of special points), got {param!r}")
    elif start is not None:
        raise InputError("`start` (a Hopf or fold event) begins a two-parameter curve: give `param` as two names")
    if isinstance(to, bool) or not isinstance(to, (int, float, np.floating)) or not math.isfinite(to):
        raise InputError(f"`to` must be a finite number, got {to!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise InputError(f"`max_steps` must be a positive integer, got {max_steps!r}")
    if resume and out is None:
        raise InputError("`resume` needs `out`, the directory of the branch to resume")
    labels = _labels(at)
    if max_refinement is not None and (isinstance(max_refinement, bool) or not isinstance(max_refinement, (int, float))
                                       or not math.isfinite(max_refinement) or max_refinement < 1):
        raise InputError(f"`max_refinement` must be a number of at least 1, got {max_refinement!r}")
    for name, value in (("ds", ds), ("ds_min", ds_min), ("ds_max", ds_max)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float, np.floating))
                                  or not math.isfinite(value) or value <= 0):
            raise InputError(f"`{name}` must be a positive number, got {value!r}")
    if estimate_error:
        from ..solvers import check_accuracy

        accuracy = DEFAULT_ACCURACY if accuracy is None else check_accuracy(accuracy)
    else:
        accuracy = None
    switched = None
    if switch is not None:
        if not isinstance(param, str) or resume:
            raise InputError("`switch` goes with one parameter name and a fresh branch (no resume)")
        family, x_bp, switched = _switched(problem, param, switch, params=params, inputs=inputs, segments=segments,
                                           integrator=integrator, step=step, rtol=rtol, atol=atol, jit=jit)
        if isinstance(family, _ShootingFamily):
            family.fixed = _fixed_settings(family.integrator, step, rtol, atol)
        x0 = x_bp
    else:
        family, x0 = _family(problem, param, guess=guess, segments=segments, integrator=integrator, step=step,
                             rtol=rtol, atol=atol, tol=tol, params=params, inputs=inputs, jit=jit, phase=phase,
                             accuracy=accuracy, start=start)
    span = abs(float(to) - float(x0[-1]))
    if ds is None:
        ds = max(span, 1e-3 * (1 + abs(float(to)))) / 50.0
    rows = []
    tangent0 = ds0 = None
    start_index = 0
    start_value = float(x0[-1])
    out_dir = Path(out) if out is not None else None
    if resume:
        rows, x0, tangent0, ds0, start_index, start_value = _load_state(out_dir, family, x0)
    if window is None:
        # A branch that wanders a whole span beyond its start and target is not going there.
        span = max(abs(float(to) - start_value), 1e-3 * (1.0 + abs(float(to))))
        window = (min(start_value, float(to)) - span, max(start_value, float(to)) + span)
    settings = Settings(to=float(to), ds=float(ds), ds_min=float(ds_min if ds_min is not None else ds * 1e-6),
                        ds_max=float(ds_max if ds_max is not None else 20 * ds), max_steps=int(max_steps),
                        arclength=bool(arclength), tol=tol, progress=progress, deadline=deadline,
                        window=(float(min(window)), float(max(window))),
                        mirror=None if mirror is None else float(mirror), accuracy=accuracy, at=labels,
                        max_refinement=None if max_refinement is None else float(max_refinement))
    engine = Engine(family, settings)

    def on_point(index, point, info):
        if index == start_index and resume:
            return
        rows.append({"point": index, **info})
        if out_dir is not None:
            _save_state(out_dir, rows, point, index, start_value)

    if switched is not None:
        # Off the branch point along the other branch's direction, onto that branch.
        x1, _ = engine.correct(x0 + settings.ds * switched, switched, natural=False)
        if x1 is None:
            raise NotFoundError(f"no branch found off the {switch['kind'].replace('_', ' ')} at {param} = "
                                f"{x0[-1]:.10g} in the switching direction: try a smaller `ds`")
        x0, tangent0 = family.accept(x1), switched
    events, stop = engine.run(x0, tangent0=tangent0, ds0=ds0, on_point=on_point, start_index=start_index, grow=grow,
                              keep_direction=switched is not None)
    if resume and (out_dir / "events.json").exists():
        # The events of the runs before (written when each of them ended) stay with the branch.
        earlier = json.loads((out_dir / "events.json").read_text()).get("events", [])
        events = [e for e in earlier if e.get("kind") not in ("target", "stopped")] + events
    frame = pd.DataFrame(rows)
    model = family.bvp.model if hasattr(family, "bvp") else family.model
    # Units of the model's names (a chain's x1 in m, beta[1] in N·s/m), for the axes of its figures.
    if isinstance(param, tuple):
        frame.attrs["free"] = param[1]
        param = param[0]
    frame.attrs["forced"] = bool(getattr(family, "forced", False))
    frame.attrs.update(events=events, stop=stop, kind=family.kind, param=param, steps=engine.steps, accuracy=accuracy,
                       limit=engine.limit, seconds=time.perf_counter() - started, units=dict(model.units))
    if hasattr(family, "tr"):
        Y, pu = family.tr.unpack(engine.last.x)
        names = list(family.tr.bvp.unknowns)
        frame.attrs.update(last_nodes=Y, last_unknowns={k: float(v) for k, v in zip(names, pu) if k != family.lam_name})
        flow = family.tr.flow
        # The discretization the last point was computed with (the accuracy control refines and
        # coarsens it along the branch): a solve from that point starts at it.
        frame.attrs["last_discretization"] = ({"rtol": float(flow.rtol), "atol": float(flow.atol)} if flow.name == "cvodes"
                                              else {"step": float(flow.h)} if hasattr(flow, "h") else {})
    if out_dir is not None:
        _write_events(out_dir, frame)
    return frame


MAX_LABELS = 10_000


def _labels(at) -> tuple:
    if at is None:
        return ()
    values = [at] if isinstance(at, (int, float, np.floating)) and not isinstance(at, bool) else at
    try:
        values = list(values)
    except TypeError:
        raise InputError(f"`at` must be a list of parameter values, got {at!r}") from None
    if len(values) > MAX_LABELS:
        raise InputError(f"`at` holds {len(values)} values; at most {MAX_LABELS} are allowed")
    for value in values:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or not math.isfinite(value):
            raise InputError(f"`at` must hold finite numbers (parameter values), got {value!r}")
    return tuple(sorted({float(v) for v in values}))


def _fixed_settings(integrator, step, rtol, atol) -> frozenset:
    """The discretization settings the caller gave for this integrator (kept as given)."""
    given = {"step": step} if integrator != "cvodes" else {"rtol": rtol, "atol": atol}
    return frozenset(name for name, value in given.items() if value is not None)


def _orbit_curve(orbit, param, start, *, segments, integrator, step, rtol, atol, jit, phase):
    """The curve of cyclic folds, period doublings or Neimark-Sacker points through ``start``, an
    event of a branch of ``orbit``'s family in one of the two parameters; the family and its first
    point."""
    from .curves import ForcedCurveFamily, OrbitCurveFamily

    vary, free = param
    kinds = ("fold", "period_doubling", "neimark_sacker")
    if not (isinstance(start, dict) and start.get("kind") in kinds and "nodes" in start):
        raise InputError("a two-parameter curve of orbits starts at a fold, period-doubling or Neimark-Sacker event "
                         "of an orbit branch (from continuation of this PeriodicSolution): give it as `start`")
    for name in (vary, free):
        if name not in orbit.params:
            raise InputError(f"unknown parameter {name!r}; expected one of: {', '.join(orbit.params)}")
    found_in = [name for name in (vary, free) if name in start]
    if len(found_in) != 1:
        raise InputError(f"the {start['kind']} event must come from a branch in {vary!r} or {free!r}")
    values = dict(orbit.params)
    values[found_in[0]] = float(start[found_in[0]])
    nodes = np.asarray(start["nodes"], dtype=float)
    flow = orbit._flow
    integ = integrator or flow.name
    # The event's own discretization: its node count, and the orbit's step (the error control refines it).
    step_tau = flow.h if step is None and integ == flow.name and hasattr(flow, "steps_per_segment") else (
        None if step is None else float(step) / orbit.period)
    options = dict(segments=nodes.shape[1] - 1 if segments is None else segments, integrator=integ, step=step_tau,
                   rtol=rtol or getattr(flow, "rtol", None), atol=atol or getattr(flow, "atol", None), jit=jit)
    inputs = dict(orbit.bvp.inputs) if orbit.bvp is not None else None
    curve_of = start["kind"]
    kappa = None
    if curve_of == "neimark_sacker":
        kappa = _cos_theta(start)
        options["kappa"] = kappa
    if not is_autonomous(orbit.model):
        rule = forcing_period_rule(orbit.model, vary, values, inputs, float(start["period"]))
        family = ForcedCurveFamily(orbit.model, vary, free, values[free], nodes, float(start["period"]), values, inputs,
                                   curve_of=curve_of, rule=rule, **options)
        unknowns = [values[free], values[vary]]
    else:
        if phase is None:
            phase = "integral" if str(orbit.stats.get("phase", "")).startswith("phase: integral") else "poincare"
        family = OrbitCurveFamily(orbit.model, vary, free, values[free], nodes, float(start["period"]), values, inputs,
                                  curve_of=curve_of, phase=phase, **options)
        unknowns = [float(start["period"]), values[free], values[vary]]
    if kappa is not None:
        unknowns.insert(len(unknowns) - 2, kappa)  # x = (nodes, [T], κ, μ, λ)
    family.fixed = _fixed_settings(integ, step, rtol, atol)
    return family, family.polish(family.tr.pack(family.start_nodes, np.array(unknowns)))


def _cos_theta(event) -> float:
    """κ = cos θ of a Neimark-Sacker event's multiplier pair e^(±iθ), or InputError."""
    try:
        multiplier = complex(*event["multiplier"])
    except (KeyError, TypeError, ValueError):
        raise InputError("a Neimark-Sacker event carries its `multiplier` (re, im): give the event of an orbit "
                         "branch") from None
    if not (math.isfinite(abs(multiplier)) and abs(multiplier.imag) > 1e-8 * abs(multiplier)):
        raise InputError(f"the event's multiplier {multiplier.real:.6g}{multiplier.imag:+.6g}i is real: a "
                         "Neimark-Sacker point has a complex pair e^(±iθ) on the unit circle")
    return multiplier.real / abs(multiplier)


def _family(problem, param, *, guess, segments, integrator, step, rtol, atol, tol, params, inputs, jit, phase=None,
            accuracy=None, start=None):

    from ..multipoint import MultipointBVP

    if isinstance(problem, MultipointBVP):
        # Its stack is the two-point problem followed; a condition value x2(12.5) is one of the
        # stack's boundary values, and the rows are read back at the problem's own times.
        segments = problem.per_piece(segments)
        family, x0 = _family(problem.stacked, problem.stacked_parameter(param), guess=problem.stacked_guess(guess),
                             segments=segments, integrator=integrator, step=step, rtol=rtol, atol=atol, tol=tol,
                             params=params, inputs=inputs, jit=jit, phase=phase, accuracy=accuracy, start=start)
        family.multipoint, family.name = problem, param
        return family, x0
    if isinstance(problem, PeriodicSolution) and isinstance(param, tuple):
        return _orbit_curve(problem, param, start, segments=segments, integrator=integrator, step=step, rtol=rtol,
                            atol=atol, jit=jit, phase=phase)
    if isinstance(problem, PeriodicSolution):
        if param not in problem.params:
            raise InputError(f"unknown parameter {param!r} to continue in; expected one of: {', '.join(problem.params)}")
        flow = problem._flow
        integ = integrator or flow.name
        if step is None and integ == flow.name and hasattr(flow, "steps_per_segment"):
            step_tau = flow.h  # the orbit's own step (refined to its accuracy): the branch starts from it
        else:
            step_tau = None if step is None else float(step) / problem.period

        if not is_autonomous(problem.model):
            if phase is not None:
                raise InputError("a forced response has the forcing's period and phase: `phase` does not apply")
            rule = forcing_period_rule(problem.model, param, problem.params, dict(problem.bvp.inputs)
                                       if problem.bvp is not None else None, problem.period)
            family = ForcedFamily(problem.model, param, problem.y_nodes, problem.period, problem.params,
                                  dict(problem.bvp.inputs) if problem.bvp is not None else None, rule=rule,
                                  segments=segments if segments is not None else len(problem.t_nodes) - 1,
                                  integrator=integ, step=step_tau, rtol=rtol or getattr(flow, "rtol", None),
                                  atol=atol or getattr(flow, "atol", None), jit=jit)
            family.fixed = _fixed_settings(integ, step, rtol, atol)
            return family, family.tr.pack(family.start_nodes, np.array([problem.params[param]]))
        if phase is None:
            phase = "integral" if str(problem.stats.get("phase", "")).startswith("phase: integral") else "poincare"
        family = PeriodicFamily(problem.model, param, problem.y_nodes, problem.period, problem.params,
                                dict(problem.bvp.inputs) if problem.bvp is not None else None,
                                segments=segments if segments is not None else len(problem.t_nodes) - 1,
                                integrator=integ, step=step_tau,
                                rtol=rtol or getattr(flow, "rtol", None), atol=atol or getattr(flow, "atol", None), jit=jit,
                                phase=phase)
        family.fixed = _fixed_settings(integ, step, rtol, atol)
        x0 = family.tr.pack(family.start_nodes, np.array([problem.period, problem.params[param]]))
        return family, x0
    if isinstance(param, tuple):
        vary, free = param
        if not isinstance(problem, Model):
            raise InputError("a two-parameter curve follows special points of a Model's equilibria: give the Model")
        if not (isinstance(start, dict) and start.get("kind") in ("hopf", "fold")):
            raise InputError("a two-parameter curve starts at a Hopf or fold event of an equilibrium continuation: "
                             "give it as `start`")
        for name in (vary, free):
            _param_index(problem, name)
        values = dict(params or {})
        found_in = [name for name in (vary, free) if name in start]
        if len(found_in) != 1:
            raise InputError(f"the {start['kind']} event must come from a continuation in {vary!r} or {free!r}")
        values[found_in[0]] = float(start[found_in[0]])
        cls = HopfCurveFamily if start["kind"] == "hopf" else FoldCurveFamily
        family = cls(problem, vary, free, start, params=values, inputs=inputs)
        return family, family.accept(family.polish(family.x0))
    if isinstance(problem, Model):
        eq = equilibrium(problem, params=params, inputs=inputs, guess=guess)
        family = EquilibriumFamily(problem, param, params=params, inputs=inputs)
        return family, np.append(eq.y, family.p[family.k])
    if isinstance(problem, BVP):
        from ..solvers import solve

        options = dict(problem.solver_options)
        def pick(value, key, default=None):
            return value if value is not None else options.get(key, default)

        chosen = pick(integrator, "integrator")
        if chosen is None and accuracy is None:
            chosen = "rk4"
        family = BVPFamily(problem, param, segments=pick(segments, "segments"), integrator=chosen or "rk4",
                           step=pick(step, "step"), rtol=pick(rtol, "rtol"), atol=pick(atol, "atol"), jit=jit)
        family.fixed = _fixed_settings(family.integrator, family.step, family.rtol, family.atol)
        # The starting point, solved as a BVP of its own (λ fixed by the placeholder row), to the
        # accuracy when one is asked: the branch then starts from the discretization that met it.
        start = family.family_bvp
        first = solve(start, "newton", segments=family.tr.M, integrator=chosen, step=family.step,
                      rtol=family.rtol, atol=family.atol, tol=tol, guess=guess, throw=False,
                      estimate_error=accuracy is not None, accuracy=accuracy, fallback=None)


        if not first.discretely_solved:
            raise InputError(f"the starting problem ({param} = {family.start_value:g}) was not solved: {first.message}")
        # One whose accuracy is not shown (a step fixed by the caller) is judged by the engine at
        # the start of the branch, which then stops there and says why.
        if accuracy is not None:
            flow = first._flow
            settings = {"integrator": flow.name}
            if hasattr(flow, "steps_per_segment"):
                settings["step"] = flow.h
            elif flow.name == "cvodes":
                settings.update(rtol=flow.rtol, atol=flow.atol)
            if any(getattr(family, key) != value for key, value in settings.items()):
                family.refine(settings, None)
        x0 = family.tr.pack(first.y_nodes, np.array(list(first.unknowns.values())))
        return family, x0
    raise InputError(f"`problem` must be a Model, a PeriodicSolution or a BVP, got {type(problem).__name__}")
