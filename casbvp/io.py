"""Problem files (TOML) <-> BVP objects, and the bundled problems.

Every key is checked: an unknown key, a missing section or a value of the wrong type raises
:class:`ProblemFileError` with one line naming the file, the key and what was expected.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path

from .bc import LinearBC, NonlinearBC
from .errors import InputError, ProblemFileError
from .models import Model, chain, duffing, rayleigh, van_der_pol
from .multipoint import MultipointBC
from .problem import BVP

MODEL_KINDS = ("chain", "ode", "van_der_pol", "rayleigh", "duffing")
_TOP_KEYS = {"title", "description", "model", "params", "inputs", "interval", "bc", "unknowns", "solver", "periodic",
             "control", "design", "equilibrium"}
CONTROL_KEYS = {"start", "horizon", "umax", "bounds", "objective", "Q", "R", "terminal_cost", "intervals", "substeps",
                "control", "initial", "terminal", "state_bounds", "A", "B", "C", "bisect_low"}
DESIGN_KEYS = {"params", "margin", "objective", "verify", "starts", "orbit_start", "amplitude_state", "max_evaluations"}
PERIODIC_KEYS = {"guess": (list, str), "period": float, "phase": (str, dict), "segments": int, "step": float,
                 "integrator": str, "rtol": float, "atol": float, "transient": float, "method": str,
                 "accuracy": float}
_CHAIN_KEYS = {"kind", "m", "k", "k3", "c", "c3", "alpha", "beta", "gamma", "inputs"}
_ODE_KEYS = {"kind", "states", "rhs", "pairs", "units", "inputs", "name"}
_NAMED_KEYS = {"van_der_pol": {"kind", "mu"}, "rayleigh": {"kind", "mu"},
               "duffing": {"kind", "delta", "alpha", "beta", "gamma", "omega"}}
SOLVER_KEYS = {"method": str, "segments": int, "integrator": str, "step": float, "rtol": float, "atol": float,
               "tol": float, "accuracy": float, "max_iter": int, "guess": (str, float), "jit": bool, "objective": str,
               "guess_file": str}


def problems_dir() -> Path:
    """Folder of the bundled problem files (``CASBVP_PROBLEMS`` overrides it).

    In a source checkout it is the top-level ``problems/``; an installed wheel carries the same
    files as ``casbvp/problems``.
    """
    env = os.environ.get("CASBVP_PROBLEMS")
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parent.parent / "problems"
    if checkout.is_dir():
        return checkout
    return Path(__file__).resolve().parent / "problems"


def bundled_problems() -> dict[str, Path]:
    """Bundled problem names (``folder/stem``) and their paths, sorted by name."""
    root = problems_dir()
    if not root.is_dir():
        return {}
    return {str(path.relative_to(root).with_suffix("")): path for path in sorted(root.rglob("*.toml"))}


def resolve(path_or_name) -> Path:
    """A path as given if it exists, else a bundled problem by name (``thesis/x``, ``x`` or ``x.toml``)."""
    path = Path(path_or_name)
    if path.is_file():
        return path
    if path.exists():
        raise ProblemFileError(f"{path}: is not a file")
    name = str(path_or_name).removesuffix(".toml")
    bundled = bundled_problems()
    if name in bundled:
        return bundled[name]
    matches = [p for key, p in bundled.items() if key.split("/")[-1] == name]
    if len(matches) == 1:
        return matches[0]
    if len(matches) > 1:
        raise ProblemFileError(f"{path_or_name}: ambiguous problem name; use one of: "
                               + ", ".join(str(m.relative_to(problems_dir()).with_suffix("")) for m in matches))
    import difflib

    close = difflib.get_close_matches(name, [*bundled, *(key.split("/")[-1] for key in bundled)], n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ProblemFileError(f"{path_or_name}: no such file or bundled problem (see `casbvp list`){hint}")


def read_problem_text(path: Path) -> str:
    """A problem file's text; a byte-order mark (as some Windows editors write) is not part of it."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise ProblemFileError(f"{path}: cannot read the file ({err.__class__.__name__})") from None


def parse_toml(text: str, where) -> dict:
    """The TOML document ``text`` (from ``where``, for messages), any failure a ProblemFileError."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ProblemFileError(f"{where}: not valid TOML: {err}") from None
    except RecursionError:  # tomllib recurses once per nesting level of arrays and inline tables
        raise ProblemFileError(f"{where}: not valid TOML: arrays or inline tables nested too deeply") from None


def _read(path):
    path = resolve(path)
    return path, parse_toml(read_problem_text(path), path)


def load(path) -> BVP:
    """Read a problem file (or a bundled problem by name) into a validated BVP."""
    path, data = _read(path)
    try:
        return from_dict(data, source=str(path))
    except ProblemFileError as err:
        raise ProblemFileError(f"{path}: {err}") from None
    except InputError as err:
        raise ProblemFileError(f"{path}: {err}") from None


class System:
    """What a problem file says about a model, without requiring a BVP: the model with its
    parameter values and inputs, the ``[periodic]`` options, and the BVP when the file has
    ``[interval]`` and ``[bc]``."""

    def __init__(self, model, params, inputs, title, periodic, bvp, source, control=None, design=None):
        self.model, self.params, self.inputs, self.title = model, params, inputs, title
        self.periodic, self.bvp, self.source = periodic, bvp, source
        # [control]: {"problem": ControlProblem, "options": {...}}; [design]: keyword arguments of
        # passive_design.
        self.control, self.design = control, design
        # [equilibrium] guess: where the search for the rest state starts (default: the origin).
        self.equilibrium_guess = None


def load_system(path) -> System:
    """Read a problem file for :func:`casbvp.periodic`, ``stability`` and equilibrium
    continuation: ``[interval]`` and ``[bc]`` may be left out."""
    path, data = _read(path)
    try:
        return system_from_dict(data, source=str(path))
    except InputError as err:
        raise ProblemFileError(f"{path}: {err}") from None


def system_from_dict(data: dict, *, source: str | None = None) -> System:
    _check_keys(data, _TOP_KEYS, "top level")
    if "model" not in data:
        raise ProblemFileError("missing section [model]")
    model, params, inputs, title = _model_part(data)
    periodic = _periodic(_section(data, "periodic", {}), model, source)
    bvp = from_dict(data, source=source) if ("interval" in data or "bc" in data) else None
    values = dict(zip(model.param_names, model.param_values(params).tolist()))
    title = title or (bvp.title if bvp else model.name)
    control = _control(data["control"], model, params, title) if "control" in data else None
    design = _design(data["design"], model, params) if "design" in data else None
    system = System(model, values, inputs, title, periodic, bvp, source, control, design)
    section = _section(data, "equilibrium", {})
    _check_keys(section, {"guess"}, "[equilibrium]")
    if "guess" in section:
        guess = _number_list(section["guess"], "equilibrium.guess")
        if len(guess) != model.n_states:
            raise ProblemFileError(f"[equilibrium] `guess` must have {model.n_states} entries (one per state), "
                                   f"got {len(guess)}")
        system.equilibrium_guess = guess
    return system


def _control(section, model: Model, params: dict, title: str) -> dict:
    from .control import INPUT_SHAPES, ControlProblem

    if not isinstance(section, dict):
        raise ProblemFileError("[control] must be a table (section)")
    _check_keys(section, CONTROL_KEYS, "[control]")
    start = _number(section.get("start", 0.0), "control.start")
    if "horizon" not in section:
        raise ProblemFileError("[control] needs `horizon` (s)")
    horizon = _number(section["horizon"], "control.horizon")
    if not horizon > 0:
        raise ProblemFileError(f"[control] `horizon` must be positive, got {horizon}")
    umax = section.get("umax")
    if isinstance(umax, dict):
        umax = {key: _number(value, f"control.umax.{key}") for key, value in umax.items()}
    elif umax is not None:
        umax = _number(umax, "control.umax")
    bounds = {key: _pair_of_numbers(value, f"control.bounds.{key}", open_sides=True)
              for key, value in _section(section, "bounds", {}, "control.").items()}
    state_bounds = {key: _pair_of_numbers(value, f"control.state_bounds.{key}", open_sides=True)
                    for key, value in _section(section, "state_bounds", {}, "control.").items()}
    initial = {key: _number(value, f"control.initial.{key}") for key, value in _section(section, "initial", {}, "control.").items()}
    terminal = {key: _number(value, f"control.terminal.{key}")
                for key, value in _section(section, "terminal", {}, "control.").items()}
    mixed = None
    if {"A", "B", "C"} & set(section):
        if not {"A", "B", "C"} <= set(section):
            raise ProblemFileError("[control] mixed-time rows need all of `A`, `B` and `C`")
        mixed = LinearBC(section["A"], section["B"], section["C"])
    weights = {}
    for key in ("Q", "R"):
        if key in section:
            weights[key] = _weight_value(section[key], f"control.{key}")
    terminal_cost = section.get("terminal_cost")
    if terminal_cost is not None and not isinstance(terminal_cost, str):
        terminal_cost = _weight_value(terminal_cost, "control.terminal_cost")
    objective = _typed(section.get("objective", "quadratic"), str, "control.objective")
    options = {}
    for key in ("intervals", "substeps"):
        if key in section:
            value = section[key]
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ProblemFileError(f"[control] `{key}` must be a positive integer, got {value!r}")
            options[key] = value
    if "control" in section:
        shape = _typed(section["control"], str, "control.control")
        if shape not in INPUT_SHAPES:
            raise ProblemFileError(f"[control] `control` must be one of {', '.join(INPUT_SHAPES)}, got {shape!r}")
        options["control"] = shape
    if "bisect_low" in section:
        options["bisect_low"] = _number(section["bisect_low"], "control.bisect_low")
    problem = ControlProblem(model, (start, start + horizon), initial=initial, terminal=terminal, bc=mixed,
                             umax=umax, bounds=bounds or None, objective=objective, state_bounds=state_bounds,
                             params=params, terminal_cost=terminal_cost, title=title, **weights)
    return {"problem": problem, "options": options}


def _design(section, model: Model, params: dict) -> dict:
    if not isinstance(section, dict):
        raise ProblemFileError("[design] must be a table (section)")
    _check_keys(section, DESIGN_KEYS, "[design]")
    design = {key: _pair_of_numbers(value, f"design.params.{key}")
              for key, value in _section(section, "params", None, "design.").items()}
    objective = _typed(section.get("objective", "abscissa"), str, "design.objective")
    if objective not in ("abscissa", "amplitude"):
        raise ProblemFileError(f"[design] `objective` must be \"abscissa\" or \"amplitude\", got {objective!r}")
    out = {"design": design, "params": params, "objective": objective}
    if "orbit_start" in section:
        out["orbit_start"] = _number_list(section["orbit_start"], "design.orbit_start")
        if len(out["orbit_start"]) != model.n_states:
            raise ProblemFileError(f"[design] `orbit_start` must have {model.n_states} entries (one per state)")
    if "amplitude_state" in section:
        out["amplitude_state"] = _typed(section["amplitude_state"], str, "design.amplitude_state")
        model.state_index(out["amplitude_state"])
    if "max_evaluations" in section:
        from .solvers import check_max_iter

        try:  # each evaluation is an orbit solve: bounded like every iteration count
            out["max_evaluations"] = check_max_iter(section["max_evaluations"], "max_evaluations")
        except InputError as err:
            raise ProblemFileError(f"[design] {err}") from None
    if "margin" in section:
        out["margin"] = _number(section["margin"], "design.margin")
    if "starts" in section:
        starts = section["starts"]
        if isinstance(starts, bool) or not isinstance(starts, int) or starts < 1:
            raise ProblemFileError(f"[design] `starts` must be a positive integer, got {starts!r}")
        out["starts"] = starts
    if "verify" in section:
        verify = _section(section, "verify", None, "design.")
        _check_keys(verify, {"duration", "initial"}, "[design.verify]")
        # The amplitude objective starts its verification on the original cycle unless told otherwise.
        initial = None if objective == "amplitude" and "initial" not in verify else {
            key: _number(value, f"design.verify.initial.{key}")
            for key, value in _section(verify, "initial", None, "design.verify.").items()}
        out["verify"] = {"duration": _number(verify.get("duration", 1000.0), "design.verify.duration")}
        if initial is not None:
            out["verify"]["initial"] = initial
        from .control import _check_verify

        _check_verify(model, out["verify"], required_initial=objective == "abscissa")
    from .control import _design_box

    _design_box(model, design)
    return out


def _pair_of_numbers(value, what: str, open_sides: bool = False):
    """[lower, upper]; with ``open_sides`` a side may be TOML's -inf / inf (a one-sided bound)."""
    if not isinstance(value, list) or len(value) != 2:
        raise ProblemFileError(f"`{what}` must be a pair [lower, upper], got {value!r}")
    out = []
    for i, item in enumerate(value):
        if open_sides and isinstance(item, float) and math.isinf(item):
            out.append(item)
        else:
            out.append(_number(item, f"{what}[{i + 1}]"))
    return tuple(out)


def _weight_value(value, what: str):
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return _number(value, what)
    if isinstance(value, list) and value and all(isinstance(row, list) for row in value):
        return [_number_list(row, f"{what}[{i + 1}]") for i, row in enumerate(value)]
    return _number_list(value, what)


def _periodic(section: dict, model: Model, source: str | None = None) -> dict:
    _check_keys(section, set(PERIODIC_KEYS), "[periodic]")
    out = {}
    for key, value in section.items():
        if key == "guess" and isinstance(value, str):
            # A trajectory over one period, relative to the problem file; read now, so a missing or
            # wrong file is said at load time, and the orbit then starts from it without simulating.
            from .solvers.stored import StoredGuess

            out[key] = StoredGuess(_beside(value, source), model, label="[periodic] guess")
        elif key == "guess":
            if not isinstance(value, list):
                raise ProblemFileError(f"[periodic] `guess` must be a start state (a list of {model.n_states} "
                                       f"numbers) or a trajectory CSV file's name, got {type(value).__name__} "
                                       f"{value!r}")
            out[key] = _number_list(value, "periodic.guess")
            if len(out[key]) != model.n_states:
                raise ProblemFileError(f"[periodic] `guess` must have {model.n_states} entries (one per state), "
                                       f"got {len(out[key])}")
        elif key == "phase":
            if isinstance(value, str):
                if value not in ("poincare", "integral"):
                    raise ProblemFileError(f"[periodic] `phase` must be \"poincare\", \"integral\" or a table "
                                           f"{{state = value}}, got {value!r}")
                out[key] = value
            elif isinstance(value, dict) and len(value) == 1:
                (state, number), = value.items()
                model.state_index(state)
                out[key] = {state: _number(number, f"periodic.phase.{state}")}
            else:
                raise ProblemFileError(f"[periodic] `phase` must be \"poincare\" or a table with one state, got {value!r}")
        elif key == "accuracy":
            from .solvers import check_accuracy

            number = _number(value, "periodic.accuracy")
            try:
                out[key] = check_accuracy(number)
            except InputError as err:
                raise ProblemFileError(f"[periodic] {err}") from None
        elif PERIODIC_KEYS[key] is float:
            out[key] = _number(value, f"periodic.{key}")
            if not out[key] > 0:
                raise ProblemFileError(f"[periodic] `{key}` must be positive, got {value}")
        elif PERIODIC_KEYS[key] is int:
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ProblemFileError(f"[periodic] `{key}` must be a positive integer, got {value!r}")
            out[key] = value
        else:
            out[key] = _typed(value, str, f"periodic.{key}")
    _check_solver_values({k: v for k, v in out.items() if k in ("integrator", "method")})
    return out


def _model_part(data: dict):
    title = _typed(data.get("title", None), str, "title", optional=True)
    params = {key: _number(value, f"params.{key}") for key, value in _section(data, "params", {}).items()}
    unknowns = {key: _number(value, f"unknowns.{key}") for key, value in _section(data, "unknowns", {}).items()}
    model = _model(_section(data, "model"), {**unknowns, **params})
    if data["model"].get("kind") == "ode":
        params = {}  # a generic ODE declares its parameters in [params]: they are the model's defaults
    inputs = {key: _number(value, f"inputs.{key}") for key, value in _section(data, "inputs", {}).items()}
    return model, params, inputs, title


def from_dict(data: dict, *, source: str | None = None) -> BVP:
    """Build a BVP from the parsed contents of a problem file."""
    _check_keys(data, _TOP_KEYS, "top level")
    for section in ("model", "interval", "bc"):
        if section not in data:
            raise ProblemFileError(f"missing section [{section}]")
    model, params, inputs, title = _model_part(data)
    unknowns = {key: _number(value, f"unknowns.{key}") for key, value in _section(data, "unknowns", {}).items()}
    interval = _section(data, "interval")
    _check_keys(interval, {"a", "b"}, "[interval]")
    for key in ("a", "b"):
        if key not in interval:
            raise ProblemFileError(f"[interval] needs `{key}`")
    a, b = _number(interval["a"], "interval.a"), _number(interval["b"], "interval.b")
    bc = _conditions(_section(data, "bc"), model, len(unknowns))
    solver = _solver(_section(data, "solver", {}), source, model)
    return BVP(model, (a, b), bc, params=params, unknowns=unknowns, inputs=inputs, title=title,
               solver_options=solver, source=source)


# -- sections -------------------------------------------------------------------------------------
def _model(section: dict, ode_params: dict) -> Model:
    kind = section.get("kind")
    if kind not in MODEL_KINDS:
        raise ProblemFileError(f"[model] kind must be one of {', '.join(MODEL_KINDS)}, got {kind!r}")
    if kind == "chain":
        _check_keys(section, _CHAIN_KEYS, "[model]")
        if "m" not in section or "k" not in section:
            raise ProblemFileError("[model] a chain needs `m` and `k` (one entry per mass)")
        lists = {key: _number_list(section[key], f"model.{key}") for key in _CHAIN_KEYS - {"kind", "inputs"} if key in section}
        n_dof = len(lists["m"])
        for key, values in lists.items():
            if len(values) != n_dof:
                raise ProblemFileError(f"[model] `{key}` has {len(values)} entries but `m` has {n_dof}; give one per mass")
        inputs = section.get("inputs", False)
        if not isinstance(inputs, (bool, list)):
            raise ProblemFileError(f"[model] `inputs` must be true/false or a list of mass numbers, got {inputs!r}")
        return chain(**lists, inputs=inputs)
    if kind == "ode":
        _check_keys(section, _ODE_KEYS, "[model]")
        states = section.get("states")
        if not isinstance(states, list) or not states or not all(isinstance(s, str) for s in states):
            raise ProblemFileError("[model] `states` must be a non-empty list of state names")
        rhs = section.get("rhs")
        if not isinstance(rhs, dict):
            raise ProblemFileError("[model.rhs] must give one string expression per state")
        pairs = section.get("pairs", None)
        if pairs is not None and (not isinstance(pairs, list) or not all(isinstance(p, list) and len(p) == 2 for p in pairs)):
            raise ProblemFileError("[model] `pairs` must be a list of [position, velocity] state-name pairs")
        units = section.get("units", {})
        if not isinstance(units, dict):
            raise ProblemFileError("[model] `units` must be a table of state = \"unit\"")
        inputs = section.get("inputs", [])
        if not isinstance(inputs, list):
            raise ProblemFileError("[model] `inputs` must be a list of input names")
        return Model(states, rhs, params=ode_params, inputs=inputs,
                     name=_typed(section.get("name", "ode"), str, "model.name"), pairs=pairs, units=units)
    _check_keys(section, _NAMED_KEYS[kind], "[model]")
    values = {key: _number(value, f"model.{key}") for key, value in section.items() if key != "kind"}
    return {"van_der_pol": van_der_pol, "rayleigh": rayleigh, "duffing": duffing}[kind](**values)


def _conditions(section: dict, model: Model, n_unknowns: int):
    keys = set(section)
    if keys & {"a", "b", "at"}:
        extra = keys - {"a", "b", "at"}
        if extra:
            raise ProblemFileError(f"[bc] mixes named values [bc.a]/[bc.b]/[bc.at] with {sorted(extra)}; use one form")
        at_a = _section(section, "a", {}, prefix="bc.")
        at_b = _section(section, "b", {}, prefix="bc.")
        if "at" not in keys:
            return LinearBC.from_values(model, at_a, at_b, extra_rows=n_unknowns)
        # [bc.at."12.5"]: named values at interior (or end) times, a multipoint problem.
        at = _section(section, "at", None, prefix="bc.")
        values = {}
        for when, table in at.items():
            if not isinstance(table, dict):
                raise ProblemFileError(f"[bc.at.\"{when}\"] must be a table of state = value, got {table!r}")
            values[when] = {state: _number(value, f"bc.at.\"{when}\".{state}") for state, value in table.items()}
        for end, table in (("a", at_a), ("b", at_b)):
            twice = sorted(set(table) & set(values.get(end, {})))
            if twice:
                raise ProblemFileError(f"[bc] gives {twice[0]!r} at t = {end} twice, in [bc.{end}] and in "
                                       f"[bc.at.\"{end}\"]; give it once")
            if table:
                values.setdefault(end, {}).update(table)
        return MultipointBC(values)
    if "g" in keys:
        _check_keys(section, {"g"}, "[bc]")
        g = section["g"]
        if not isinstance(g, list) or not all(isinstance(item, str) for item in g):
            raise ProblemFileError("[bc] `g` must be a list of string expressions")
        if any(_names_state_at_time(text, model) for text in g):
            return MultipointBC(g=g)  # x1(12.5), v1(b): states at named times
        return NonlinearBC(g)
    if "times" in keys:
        _check_keys(section, {"times", "A", "C"}, "[bc]")
        if not {"A", "C"} <= keys:
            raise ProblemFileError("[bc] rows at several times need `times`, `A` (one matrix per time) and `C`")
        return MultipointBC(times=section["times"] if isinstance(section["times"], list) else [section["times"]],
                            A=section["A"], C=section["C"])
    if keys >= {"A", "B", "C"}:
        _check_keys(section, {"A", "B", "C"}, "[bc]")
        return LinearBC(section["A"], section["B"], section["C"])
    raise ProblemFileError("[bc] must have [bc.a]/[bc.b] (and [bc.at.\"t\"]) named values, A/B/C matrices, "
                           "times/A/C rows, or g expressions")


def _names_state_at_time(text: str, model: Model) -> bool:
    from .multipoint import _state_at_time

    return bool(_state_at_time(model.states).search(text))


def _solver(section: dict, source: str | None = None, model: Model | None = None) -> dict:
    _check_keys(section, set(SOLVER_KEYS), "[solver]")
    out = {}
    for key, value in section.items():
        expected = SOLVER_KEYS[key]
        if key == "guess_file":
            # A trajectory saved from an earlier verified run (t and one column per state), relative
            # to the problem file; read now, so a missing or wrong file is said at load time.
            path = _beside(_typed(value, str, "solver.guess_file"), source)
            from .solvers.stored import StoredGuess

            StoredGuess(path, model)
            out[key] = str(path)
        elif key == "guess":
            if isinstance(value, bool) or not isinstance(value, (str, int, float)):
                raise ProblemFileError(f"[solver] `guess` must be \"zeros\", \"simulate\" or a number, got {value!r}")
            out[key] = value
        elif expected is float:
            out[key] = _number(value, f"solver.{key}")
        elif expected is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ProblemFileError(f"[solver] `{key}` must be an integer, got {value!r}")
            out[key] = value
        else:
            out[key] = _typed(value, expected, f"solver.{key}")
    _check_solver_values(out)
    return out


def _beside(name: str, source: str | None) -> Path:
    """A file named in a problem file: relative to that file's folder."""
    path = Path(name)
    if not path.is_absolute() and source is not None:
        path = Path(source).resolve().parent / path
    return path


def _check_solver_values(options: dict) -> None:
    """The [solver] values that can be judged without solving, judged at load time."""
    from .integrators import INTEGRATORS
    from .solvers import METHODS

    choices = {"method": tuple(METHODS), "integrator": INTEGRATORS, "objective": ("feasibility", "least-squares")}
    for key, allowed in choices.items():
        if key in options and options[key] not in allowed:
            raise ProblemFileError(f"[solver] unknown {key} {options[key]!r}; expected one of: {', '.join(allowed)}")
    for key in ("segments", "max_iter"):
        if key in options and options[key] < 1:
            raise ProblemFileError(f"[solver] `{key}` must be a positive integer, got {options[key]}")
    for key in ("step", "rtol", "atol", "tol"):
        if key in options and not options[key] > 0:
            raise ProblemFileError(f"[solver] `{key}` must be positive, got {options[key]}")
    if "accuracy" in options:
        from .solvers import check_accuracy

        try:
            check_accuracy(options["accuracy"])
        except InputError as err:
            raise ProblemFileError(f"[solver] {err}") from None
    guess = options.get("guess")
    if isinstance(guess, str) and guess not in ("zeros", "simulate"):
        raise ProblemFileError(f"[solver] `guess` must be \"zeros\", \"simulate\" or a number, got {guess!r}")


# -- checks ---------------------------------------------------------------------------------------
def _section(data: dict, key: str, default=None, prefix: str = ""):
    if key not in data:
        if default is None:
            raise ProblemFileError(f"missing section [{prefix}{key}]")
        return default
    value = data[key]
    if not isinstance(value, dict):
        raise ProblemFileError(f"[{prefix}{key}] must be a table (section), got {type(value).__name__}")
    return value


def _check_keys(table: dict, allowed: set, where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ProblemFileError(f"unknown key(s) {unknown} in {where}; expected some of: {', '.join(sorted(allowed))}")


def _typed(value, expected, what: str, optional: bool = False):
    if value is None and optional:
        return None
    if not isinstance(value, expected) or (expected is not bool and isinstance(value, bool)):
        name = expected.__name__ if isinstance(expected, type) else " or ".join(t.__name__ for t in expected)
        raise ProblemFileError(f"`{what}` must be of type {name}, got {type(value).__name__} {value!r}")
    return value


def _number(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProblemFileError(f"`{what}` must be a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ProblemFileError(f"`{what}` must be finite, got {value}")
    return value


def _number_list(value, what: str) -> list[float]:
    if not isinstance(value, list) or not value:
        raise ProblemFileError(f"`{what}` must be a non-empty list of numbers, got {type(value).__name__} {value!r}")
    return [_number(item, f"{what}[{i + 1}]") for i, item in enumerate(value)]
