"""Figures in the style of the thesis: x-t curves per mass, phase planes (v against x), and the
comparison of several methods on one problem."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def _pyplot():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg") and not _has_display():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _has_display() -> bool:
    import os

    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _panels(model):
    """(position, velocity) per degree of freedom; a generic model plots each state alone."""
    if model.pairs:
        return list(model.pairs)
    return [(state, None) for state in model.states]


def _finish(fig, path):
    if path is not None:
        fig.savefig(path, dpi=120)
        import matplotlib.pyplot as plt

        plt.close(fig)
    return fig


def _wrap(text: str, max_chars: int) -> list[str]:
    """``text`` in as few lines of at most ``max_chars`` as it needs, of about equal length: a
    title that needs two lines gets two halves, not a full line and an orphaned word."""
    import math
    import textwrap

    if len(text) <= max_chars:
        return [text]
    count = math.ceil(len(text) / max_chars)
    for width in range(math.ceil(len(text) / count), max_chars + 1):
        lines = textwrap.wrap(text, width)
        if len(lines) <= count:
            return lines
    return textwrap.wrap(text, max_chars)


def _suptitle(fig, text: str, fontsize: float = 10):
    """The figure's title, each line wrapped to the figure's width (never running off both edges,
    as a 90-character title does over a 4-inch phase plane)."""
    # About 0.55 em per character in DejaVu Sans; 0.6 leaves a margin at the edges.
    max_chars = max(30, int(fig.get_figwidth() * 72 / (0.6 * fontsize)))
    lines = [part for line in text.split("\n") for part in _wrap(line, max_chars)]
    # Titles are text (a problem file's title, a model's name), not mathtext: a stray '$' or '^'
    # between dollars must not fail the figure after the solve.
    return fig.suptitle("\n".join(lines), fontsize=fontsize, parse_math=False)


# Above this many segments the shooting nodes on a curve read as scattered data points: they are
# drawn as ticks along the time axis instead.
_NODE_DOTS_UP_TO = 60


def _draw_nodes(ax, t_nodes, y_nodes):
    if len(t_nodes) - 1 <= _NODE_DOTS_UP_TO:
        ax.plot(t_nodes, y_nodes, "o", ms=2.5, mfc="none", mew=0.7, color="tab:red", alpha=0.7,
                label="shooting nodes")
    else:
        ax.plot(t_nodes, np.zeros_like(t_nodes), "|", ms=5, mew=0.5, color="0.45",
                transform=ax.get_xaxis_transform(), clip_on=False, label=f"segment ends ({len(t_nodes) - 1})")


# Above this many points of ``default_times`` a figure is drawn from a thinned copy of the saved
# trajectory instead of from new evaluations (100 000 segments made 2 million points, re-integrated
# twice per figure: minutes for what a few thousand points show).
_PLOT_FROM_TRAJECTORY_ABOVE = 4001
# ... and so is a solution on more segments than this (its saved trajectory is the nodes, a sample
# finer than a figure shows; refining between them would re-integrate every segment each round).
_PLOT_FROM_TRAJECTORY_SEGMENTS = 2000


def plot_times(solution, *, rtol: float = 5e-4, max_points: int = 100_000, rounds: int = 8):
    """(t, y) for drawing a solution: the uniform sample of ``default_times`` refined where the curve
    bends, until each midpoint lies within ``rtol`` of its state's range from the chord (well below
    a pixel), so a fast transient is smooth and not a polygon.  Where ``default_times`` has more
    points than a figure needs, the saved trajectory is thinned to about 2001 of its points and
    its points put back where the curve bends, by the same rule."""
    t = solution.default_times()
    many = t.size > _PLOT_FROM_TRAJECTORY_ABOVE or len(solution.t_nodes) - 1 > _PLOT_FROM_TRAJECTORY_SEGMENTS
    if many and hasattr(solution, "_trajectory"):
        return _thinned(*solution._trajectory(), rtol=rtol, max_points=max_points)
    y = solution(t)
    span = np.ptp(y, axis=1)
    scale = np.where(np.isfinite(span) & (span > 0), span, 1.0)[:, None]
    for _ in range(rounds):
        middle = 0.5 * (t[:-1] + t[1:])
        y_mid = solution(middle)
        bent = np.any(np.abs(y_mid - 0.5 * (y[:, :-1] + y[:, 1:])) > rtol * scale, axis=0)
        if not bent.any() or t.size + bent.sum() > max_points:
            break
        t_all = np.concatenate([t, middle[bent]])
        order = np.argsort(t_all, kind="stable")
        t, y = t_all[order], np.concatenate([y, y_mid[:, bent]], axis=1)[:, order]
    return t, y


def _range_scale(y):
    span = np.ptp(y, axis=1)
    return np.where(np.isfinite(span) & (span > 0), span, 1.0)[:, None]


def _thinned(t, y, *, rtol: float, max_points: int, start: int = 2001):
    """A subset of the sample (t, y): about ``start`` evenly spread points, then, while a chord
    between two kept points misses the sample point halfway between them by more than ``rtol`` of
    the state's range, that point too (at most ``max_points``)."""
    scale = _range_scale(y)
    keep = np.unique(np.linspace(0, t.size - 1, min(start, t.size)).round().astype(int))
    while keep.size < max_points:
        left, right = keep[:-1], keep[1:]
        middle = (left + right) // 2
        open_ = middle > left
        left, right, middle = left[open_], right[open_], middle[open_]
        weight = (t[middle] - t[left]) / (t[right] - t[left])
        chord = y[:, left] + weight * (y[:, right] - y[:, left])
        bent = np.any(np.abs(y[:, middle] - chord) > rtol * scale, axis=0)
        if not bent.any():
            break
        keep = np.union1d(keep, middle[bent][: max_points - keep.size])
    return t[keep], y[:, keep]


def plot_xt(solution, path=None, *, t=None):
    """One panel per mass: displacement against time over the whole horizon."""
    plt = _pyplot()
    t, y = plot_times(solution) if t is None else (np.asarray(t, dtype=float), solution(t))
    model = solution.model
    panels = _panels(model)
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.2 + 1.8 * len(panels)), sharex=True, squeeze=False)
    for ax, (x_name, _) in zip(axes[:, 0], panels):
        i = model.states.index(x_name)
        ax.plot(t, y[i], lw=0.9, color="tab:blue", label="trajectory")
        if solution.method != "simulate":
            _draw_nodes(ax, solution.t_nodes, solution.y_nodes[i])
        ax.set_ylabel(model.state_label(x_name))
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="k", lw=0.5)
        for j, when in enumerate(getattr(solution.bvp, "times", ())[1:-1]):
            # A multipoint problem's interior condition times, where its pieces meet.
            ax.axvline(when, color="tab:green", lw=0.8, ls=":", label="condition time" if j == 0 else None)
    axes[-1, 0].set_xlabel("t (s)")
    # Outside the axes, so it never hides the end of a curve.
    axes[0, 0].legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, fontsize=8, frameon=False)
    _suptitle(fig, _title(solution), 10)
    fig.tight_layout()
    return _finish(fig, path)


def plot_phase(solution, path=None, *, t=None):
    """Phase plane of each mass: velocity against displacement, start and end marked."""
    plt = _pyplot()
    t, y = plot_times(solution) if t is None else (np.asarray(t, dtype=float), solution(t))
    model = solution.model
    pairs = list(model.pairs) or [(model.states[2 * j], model.states[2 * j + 1]) for j in range(model.n_states // 2)]
    fig, axes = plt.subplots(1, len(pairs), figsize=(max(5.2, 4.2 * len(pairs)), 4.0), squeeze=False)
    for ax, (x_name, v_name) in zip(axes[0], pairs):
        i, j = model.states.index(x_name), model.states.index(v_name)
        ax.plot(y[i], y[j], lw=0.8, color="tab:blue")
        # The end first and larger, hollow: on a closed orbit it lies on the start.
        ax.plot(y[i, -1], y[j, -1], "s", mfc="none", color="tab:red", ms=9, label=f"t = {t[-1]:g} s")
        ax.plot(y[i, 0], y[j, 0], "o", color="tab:green", ms=5, label=f"t = {t[0]:g} s")
        ax.set_xlabel(model.state_label(x_name))
        ax.set_ylabel(model.state_label(v_name))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    _suptitle(fig, _title(solution), 10)
    fig.tight_layout()
    return _finish(fig, path)


def _title(solution) -> str:
    if solution.method == "simulate":
        return f"{solution.title}\ninitial value problem, {solution.stats.get('integrator', '')}"
    if not solution.success:
        return f"{solution.title}\n{solution.method}: NOT solved ({solution.status.value}), last iterate shown"
    error = solution.error_estimate
    accuracy = f", est. error {error:.0e}" if error is not None else ""
    return (f"{solution.title}\n{solution.method}, {len(solution.t_nodes) - 1} segments: residual "
            f"{solution.max_residual:.0e}{accuracy}")


_COMPARISON_STYLES = [("tab:blue", "-"), ("tab:orange", "--"), ("tab:green", "-."), ("tab:red", ":"),
                      ("tab:purple", "-"), ("tab:brown", "--"), ("tab:pink", "-."), ("tab:olive", ":")]


def plot_comparison(frame, path=None):
    """The trajectories of a :func:`casbvp.compare` run over each other, with the reference.

    One row of panels per mass (per state for a generic model): left, the displacement of every
    method and the reference against time; right, each method's deviation from the reference,
    ``|x(t) - x_ref(t)|``, on a log scale (the curves on the left coincide at plotting scale).
    A run that did not solve is drawn dashed while its error stays below 100 %, and otherwise
    only named in the title.

    Parameters
    ----------
    frame : pandas.DataFrame
        As returned by :func:`casbvp.compare` (its ``attrs["trajectories"]``).
    path : str or Path, optional
        Where to save the figure (PNG at 120 dpi); the figure is closed then.
    """
    from .errors import InputError

    data = frame.attrs.get("trajectories")
    if data is None:
        raise InputError("`frame` must be a DataFrame returned by casbvp.compare (attrs['trajectories'] is missing)")
    plt = _pyplot()
    t, ref = data.t, data.reference
    panels = [x for x, _ in data.pairs] or list(data.states)
    fig, axes = plt.subplots(len(panels), 2, figsize=(12, 2.2 + 1.8 * len(panels)), sharex=True, squeeze=False,
                             gridspec_kw={"width_ratios": [3, 2]})
    reference = frame.attrs.get("reference", {})
    rtol = reference.get("rtol")  # None for a reference never computed (a time limit) or whose process died
    ref_label = ("reference (given)" if reference.get("source") == "given" else
                 f"reference ({reference.get('method')}, {reference.get('integrator')}"
                 + ("" if rtol is None else f" {rtol:g}") + ")")
    hidden = []
    largest = np.zeros(len(panels))  # per panel, the largest deviation drawn
    for k, record in enumerate(frame.to_dict("records")):
        y = data.samples.get(record["method"])
        error = record["error"]
        drawable = y is not None and bool(np.all(np.isfinite(y))) and (
            record["success"] or (error == error and error <= 1.0))  # error == error: not NaN
        if not drawable:
            if y is None or not np.all(np.isfinite(y)):
                why = "no finite trajectory"
            elif error == error:
                why = f"error {error:.1e}, over 100 %"
            else:  # an unsolved run's last iterate, with no reference to say how far off it is
                why = "not solved, error not measured"
            hidden.append(f"{record['method']} ({record['status']}: {why})")
            continue
        color, style = _COMPARISON_STYLES[k % len(_COMPARISON_STYLES)]
        if not record["success"]:
            style = "--"
        label = record["method"] if record["success"] else f"{record['method']} (NOT solved: {record['status']})"
        for j, ((ax, dev), x_name) in enumerate(zip(axes, panels)):
            i = data.states.index(x_name)
            ax.plot(t, y[i], lw=0.9, ls=style, color=color, label=label)
            if ref is not None:
                deviation = np.abs(y[i] - ref[i])
                largest[j] = max(largest[j], float(np.max(deviation)))
                dev.semilogy(t, np.where(deviation > 0, deviation, np.nan), lw=0.8, ls=style, color=color, label=label)
    for j, ((ax, dev), x_name) in enumerate(zip(axes, panels)):
        i = data.states.index(x_name)
        if ref is not None:
            ax.plot(t, ref[i], lw=3.0, color="0.75", zorder=0, label=ref_label)
            if largest[j] > 0:  # six decades below the largest: the near-zero dips and t = a say nothing
                dev.set_ylim(bottom=largest[j] * 1e-6)
        else:
            dev.text(0.5, 0.5, "no reference", transform=dev.transAxes, ha="center", va="center", color="0.4")
        ax.set_ylabel(data.labels.get(x_name, x_name))
        # Units follow the state's label ("x1 (m)"), as the left panels show them.
        unit = data.labels.get(x_name, x_name)[len(x_name):].strip()
        dev.set_ylabel(f"|{x_name} - {x_name}_ref| {unit}".strip())
        for a in (ax, dev):
            a.grid(alpha=0.3)
        ax.axhline(0.0, color="k", lw=0.5)
    if len(hidden) == len(frame):
        # Nothing to compare: say so where the curves would be, not with empty axes.
        why = "every method failed; nothing to draw:\n" + "\n".join(hidden)
        for ax, dev in axes:
            ax.text(0.5, 0.5, why, transform=ax.transAxes, ha="center", va="center", color="0.3", wrap=True)
            if ref is not None:
                dev.set_yscale("linear")
                dev.set_yticks([])
                dev.text(0.5, 0.5, "no deviation to show", transform=dev.transAxes, ha="center", va="center",
                         color="0.4")
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    if axes[0, 0].get_legend_handles_labels()[0]:  # a legend without entries is a matplotlib warning
        axes[0, 0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, fontsize=8, frameon=False)
    title = f"{data.title}\nmethods against the reference"
    if reference.get("success") is False:
        title += " (reference NOT available: errors not measured)"
    if hidden:
        title += "; not drawn: " + ", ".join(hidden)
    _suptitle(fig, title, 10)
    fig.tight_layout()
    return _finish(fig, path)


# -- stability and continuation -------------------------------------------------------------------
_STYLE = {"stable": "-", "unstable": "--", "inconclusive": ":", "marginal": ":"}


def _runs(frame, x_column, y_column):
    """(stability, x, y) of consecutive points of equal stability.  Where the stability changes,
    both runs end at the interpolated crossing of the stability margin (largest real part 0 for
    equilibria, largest non-trivial multiplier modulus 1 for orbits), so the line changes style
    where the stability does, not at the nearest computed point."""
    if len(frame) == 0:
        return
    labels = list(frame["stability"]) if "stability" in frame else ["solutions"] * len(frame)
    x, y = frame[x_column].to_numpy(float), frame[y_column].to_numpy(float)
    margin = None
    if "max_real" in frame:
        margin = frame["max_real"].to_numpy(float)
    elif "max_multiplier" in frame:
        margin = frame["max_multiplier"].to_numpy(float) - 1.0
    start_x, start_y, start = [], [], 0
    for i in range(1, len(labels) + 1):
        if i < len(labels) and labels[i] == labels[start]:
            continue
        xs, ys = list(start_x) + list(x[start:i]), list(start_y) + list(y[start:i])
        start_x, start_y = [], []
        if i < len(labels):
            w = 1.0
            if margin is not None and np.isfinite(margin[i - 1]) and np.isfinite(margin[i]) and margin[i - 1] != margin[i]:
                w = float(np.clip(margin[i - 1] / (margin[i - 1] - margin[i]), 0.0, 1.0))
            bx, by = x[i - 1] + w * (x[i] - x[i - 1]), y[i - 1] + w * (y[i] - y[i - 1])
            xs.append(bx)
            ys.append(by)
            start_x, start_y = [bx], [by]
        yield labels[start], np.array(xs), np.array(ys)
        start = i


def plot_bifurcation(branches, path=None, *, state=None, title=None):
    """Bifurcation diagram: amplitude (periodic orbits; 0 for equilibria, or the equilibrium's
    value of ``state``) and period against the parameter; stable solid, unstable dashed; Hopf
    points (stars), folds (triangles) and branch points (squares) marked.

    ``branches``: one DataFrame from :func:`casbvp.continuation` or a list of them (same parameter).
    """
    import pandas as pd

    plt = _pyplot()
    if isinstance(branches, pd.DataFrame):
        branches = [branches]
    param = branches[0].attrs.get("param")
    units = branches[0].attrs.get("units", {})

    def label(text, name):
        return f"{text} ({units[name]})" if name in units else text

    # A forced response's period is the forcing's: its panel would say nothing (a frequency response
    # is drawn as engineers draw it, amplitude against the forcing parameter).
    periodic = [b for b in branches if b.attrs.get("kind") in ("periodic", "bvp") and not b.attrs.get("forced")]
    fig, axes = plt.subplots(2 if periodic else 1, 1, figsize=(8, 6.5 if periodic else 4.5), sharex=True, squeeze=False)
    ax_amp = axes[0, 0]
    colors = iter(["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"])
    marked = set()

    def mark(ax, x, y, kind):
        style = {"hopf": ("*", 13, "tab:orange"), "fold": ("v", 9, "k"), "branch_point": ("s", 8, "tab:gray"),
                 "period_doubling": ("D", 8, "tab:purple"), "neimark_sacker": ("P", 10, "tab:green")}
        if kind not in style:
            return
        marker, size, color = style[kind]
        ax.plot([x], [y], marker, ms=size, color=color, zorder=5, label=None if kind in marked else kind.replace("_", " "))
        marked.add(kind)

    for branch in branches:
        kind = branch.attrs.get("kind")
        color = next(colors)
        x = branch[param].to_numpy()
        if kind == "periodic":
            states = [c[len("amplitude_"):] for c in branch.columns if c.startswith("amplitude_")]
            name = state if state in states else states[0]
            column = f"amplitude_{name}"
            ylabel = label(f"amplitude of {name}", name)
        elif kind == "equilibrium":
            states = [c for c in branch.columns if c not in (param, "point", "max_real", "eigenvalues", "stability",
                                                             "residual", "ds", "corrector_iterations", "event")]
            column = state if state in states else states[0]
            ylabel = label(column, column)
        else:
            column = "max_abs_state"
            ylabel = "max |state| over the nodes"
        for stability, xs, ys in _runs(branch, param, column):
            smooth_x, smooth_y = _smooth(xs, ys)
            ax_amp.plot(smooth_x, smooth_y, _STYLE.get(stability, "-"), color=color, lw=1.4,
                        label=f"{kind}: {stability}" if kind != "bvp" else "BVP solutions")
        ax_amp.plot(x, branch[column].to_numpy(float), ".", color=color, ms=4)  # the computed points
        for event in branch.attrs.get("events", []):
            if event["kind"] in ("hopf", "fold", "branch_point", "period_doubling", "neimark_sacker"):
                value = event.get(param)
                y = np.interp(value, *(_monotone(x, branch[column].to_numpy(), event.get("index")))) \
                    if value is not None else None
                if y is not None:
                    mark(ax_amp, value, y, event["kind"])
        if kind == "bvp":
            # The free values at t = a: what the continuation is really solving for.
            spans = {c: float(np.ptp(branch[c].to_numpy(float))) for c in branch.columns if c.endswith("(a)")}
            largest = max(spans.values(), default=0.0)
            free = [c for c, span in spans.items() if span > 0.01 * largest]
            for name in free:
                axes[1, 0].plot(x, branch[name], "-", lw=1.2, label=name)
            axes[1, 0].set_ylabel("free values at t = a")
            axes[1, 0].legend(fontsize=8, loc="best")
            axes[1, 0].grid(alpha=0.3)
        if kind == "periodic" and not branch.attrs.get("forced"):
            for stability, xs, ys in _runs(branch, param, "period"):
                axes[1, 0].plot(xs, ys, _STYLE.get(stability, "-"), color=color, lw=1.4, marker=".", ms=4)
            period = branch["period"].to_numpy(float)
            # A nearly constant period reads better with an offset than with twelve-digit ticks.
            axes[1, 0].ticklabel_format(axis="y", useOffset=bool(np.ptp(period) < 1e-5 * np.max(np.abs(period))))
            axes[1, 0].set_ylabel("period (s)")
            axes[1, 0].grid(alpha=0.3)
    ax_amp.set_ylabel(ylabel)
    ax_amp.grid(alpha=0.3)
    handles, labels = ax_amp.get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    ax_amp.legend(unique.values(), unique.keys(), fontsize=8, loc="best")
    axes[-1, 0].set_xlabel(label(param, param))
    what = "solid: stable, dashed: unstable" if any(b.attrs.get("kind") != "bvp" for b in branches) else "BVP solutions"
    _suptitle(fig, title or f"branch in {param} ({what})")
    fig.tight_layout()
    return _finish(fig, path)


def plot_boundary(curves, path=None, *, sweep=None, title=None):
    """Curves of Hopf points and folds of equilibria, or of special points of orbits, in two
    parameters (the stability boundary itself), over the stability map of a sweep of the same plane when ``sweep`` is given; a Hopf
    curve solid where it is supercritical (soft), dashed where subcritical (hard); codimension-two
    points marked."""
    import pandas as pd

    if isinstance(curves, pd.DataFrame):
        curves = [curves]
    vary, free = curves[0].attrs["param"], curves[0].attrs["free"]
    units = curves[0].attrs.get("units", {})
    if sweep is not None:
        from .sweep import plot_map

        params = list(sweep.attrs.get("params") or [])
        x, y = (vary, free) if params[:1] != [free] else (free, vary)
        missing = [name for name in (x, y) if name not in sweep.columns]
        if missing:
            raise InputError(f"the sweep does not vary {', '.join(missing)}: its map is of another plane")
        fig = plot_map(sweep, x=x, y=y)
        ax = fig.axes[0]
    else:
        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(7.5, 5.5))
        x, y = vary, free
    # Apart from the black contour a sweep map draws: the continued curve lies on it where both agree.
    colors = {"hopf_curve": "tab:green", "fold_curve": "tab:purple", "neimark_sacker_curve": "tab:cyan"}
    names = {"hopf_curve": "Hopf curve", "cyclic_fold_curve": "cyclic fold curve",
             "period_doubling_curve": "period-doubling curve", "neimark_sacker_curve": "Neimark-Sacker curve"}
    markers = {"bautin": ("o", "tab:red"), "bogdanov_takens": ("s", "tab:orange"), "zero_hopf": ("^", "tab:green"),
               "cusp": ("D", "tab:blue"), "resonance_1_1": ("s", "tab:red"), "resonance_1_2": ("D", "tab:red"),
               "resonance_1_3": ("^", "tab:orange"), "resonance_1_4": ("v", "tab:orange"),
               "fold_flip": ("P", "tab:brown"), "fold_neimark_sacker": ("X", "tab:pink"),
               "flip_neimark_sacker": ("X", "tab:olive")}
    seen = set()
    for curve in curves:
        kind = curve.attrs.get("kind")
        color = colors.get(kind, "k")
        name = names.get(kind, "fold curve")
        if kind == "hopf_curve" and "criticality" in curve:
            frame = curve.rename(columns={"criticality": "stability"})
            for criticality, xs, ys in _runs(frame, x, y):
                label = f"{name} ({criticality})"
                xs, ys = _smooth(xs, ys)
                ax.plot(xs, ys, "--" if criticality == "subcritical" else "-", color=color, lw=2.2,
                        label=None if label in seen else label)
                seen.add(label)
        else:
            xs, ys = _smooth(curve[x].to_numpy(float), curve[y].to_numpy(float))
            ax.plot(xs, ys, ":", color=color, lw=2.2, label=None if name in seen else name)
            seen.add(name)
        for event in curve.attrs.get("events", []):
            if event["kind"] in markers and x in event and y in event:
                marker, c = markers[event["kind"]]
                label = event["kind"].replace("resonance_1_", "resonance 1:").replace("_", "-")
                ax.plot([event[x]], [event[y]], marker, ms=9, color=c, zorder=6, label=None if label in seen else label)
                seen.add(label)
    if sweep is None:
        ax.set_xlabel(f"{x} ({units[x]})" if x in units else x)
        ax.set_ylabel(f"{y} ({units[y]})" if y in units else y)
        ax.grid(alpha=0.3)
        _suptitle(fig, title or f"stability boundary in ({x}, {y})")
    elif title:
        _suptitle(fig, title)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _finish(fig, path)


def _smooth(xs, ys, per_interval: int = 12):
    """The curve through computed points drawn smooth: monotone cubic (PCHIP) interpolation of x
    and y in the chord length between them, which passes every point and does not overshoot (a
    fold stays where it was found).  The points themselves are what was computed."""
    from scipy.interpolate import PchipInterpolator

    xs, ys = np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)
    keep = np.isfinite(xs) & np.isfinite(ys)
    xs, ys = xs[keep], ys[keep]
    if xs.size < 3:
        return xs, ys
    span_x, span_y = max(np.ptp(xs), 1e-300), max(np.ptp(ys), 1e-300)
    chord = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs) / span_x, np.diff(ys) / span_y))])
    distinct = np.concatenate([[True], np.diff(chord) > 0])
    chord, xs, ys = chord[distinct], xs[distinct], ys[distinct]
    if chord.size < 3:
        return xs, ys
    fine = np.linspace(0.0, chord[-1], per_interval * (chord.size - 1) + 1)
    return PchipInterpolator(chord, xs)(fine), PchipInterpolator(chord, ys)(fine)


def _monotone(x, y, index):
    """The two rows around an event (the branch may turn back, so interpolate locally)."""
    if index is None or index <= 0 or index >= len(x):
        order = np.argsort(x)
        return x[order], y[order]
    pair = slice(index - 1, index + 1)
    xs, ys = x[pair], y[pair]
    order = np.argsort(xs)
    return xs[order], ys[order]


def plot_multipliers(orbit, path=None):
    """Floquet multipliers in the complex plane with the unit circle (and their log-moduli, which
    show the ones too small to see)."""
    plt = _pyplot()
    fig, (ax, ax_log) = plt.subplots(1, 2, figsize=(10.5, 4.2), gridspec_kw={"wspace": 0.65})
    theta = np.linspace(0, 2 * np.pi, 400)
    ax.plot(np.cos(theta), np.sin(theta), "k-", lw=0.8, label="unit circle")
    values = np.asarray(orbit.multipliers)
    ax.plot(values.real, values.imag, "o", color="tab:red", label="multipliers")
    if np.isfinite(orbit.trivial_multiplier):
        ax.plot([orbit.trivial_multiplier.real], [orbit.trivial_multiplier.imag], "s", mfc="none", ms=11,
                color="tab:blue", label="trivial (accuracy check)")
    ax.set_aspect("equal")
    ax.set_xlabel("Re λ")
    ax.set_ylabel("Im λ")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    logs = np.asarray(orbit.log_multipliers) / np.log(10)
    index = np.arange(1, len(logs) + 1)
    trivial = np.isclose(values, orbit.trivial_multiplier, rtol=0, atol=1e-12) if np.isfinite(orbit.trivial_multiplier) \
        else np.zeros(len(values), dtype=bool)
    ax_log.vlines(index, 0.0, logs, color="tab:gray", lw=1)
    ax_log.plot(index[~trivial], logs[~trivial], "o", color="tab:red", label="non-trivial")
    ax_log.plot(index[trivial], logs[trivial], "s", mfc="none", ms=11, color="tab:blue", label="trivial")
    for i, value, log in zip(index, values, logs):
        ax_log.annotate(f"|λ| = {abs(value):.3g}", (i, log), textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax_log.set_xticks(index)
    ax_log.set_xlim(0.5, len(logs) + 0.9)
    ax_log.margins(y=0.1)  # room for the labels above the top marker (|λ| = 1 ran into the frame)
    ax_log.legend(fontsize=8, loc="lower left")
    ax_log.set_xlabel("multiplier (by decreasing modulus)")
    ax_log.set_ylabel("log10 |λ|")
    ax_log.grid(alpha=0.3)
    _suptitle(fig, f"Floquet multipliers: period {orbit.period:.8g} s, {orbit.stability}", 10)
    fig.subplots_adjust(left=0.07, right=0.97, bottom=0.13, top=0.88)
    return _finish(fig, path)


# -- control -----------------------------------------------------------------------------------------
def _control_title(solution) -> str:
    if solution.success:
        state = (f"optimal control, {solution.grid.N} intervals x {solution.grid.substeps} RK4: cost "
                 f"{solution.cost:.6g} (re-simulated)")
    else:
        state = f"optimal control NOT solved ({solution.status.value}): last iterate shown"
    return f"{solution.title}\n{state}"


def _input_panel(ax, solution, t, label="optimal", color="tab:blue", bounds=True):
    """u(t) of every input, named once ("optimal u1"; "optimal" alone for a single input, whose
    name the axis carries), with the bounds dotted."""
    model = solution.model
    u = solution.u(t)
    for k, name in enumerate(model.inputs):
        style = ["-", "--", "-.", ":"][k % 4]
        ax.plot(t, u[k], style, lw=1.0, color=color if len(model.inputs) == 1 else None,
                label=f"{label} {name}" if len(model.inputs) > 1 else label, drawstyle="steps-post"
                if solution.grid.control == "constant" else "default")
    if bounds:
        problem = solution.problem
        values = sorted(set(problem.lower[np.isfinite(problem.lower)].tolist()
                            + problem.upper[np.isfinite(problem.upper)].tolist()))
        for value in values:
            ax.axhline(value, color="tab:red", lw=0.8, ls=":", label="bound" if value == values[0] else None)
    units = {model.units.get(name) for name in model.inputs}
    unit = f" ({units.pop()})" if len(units) == 1 and None not in units else ""
    ax.set_ylabel((model.inputs[0] if len(model.inputs) == 1 else "input") + unit)
    ax.grid(alpha=0.3)


def plot_control(solution, path=None, *, t=None):
    """Controlled (re-simulated) and uncontrolled responses, one panel per mass, and u(t) with its bounds."""
    plt = _pyplot()
    t = solution.default_times() if t is None else np.asarray(t, dtype=float)
    model = solution.model
    panels = _panels(model)
    fig, axes = plt.subplots(len(panels) + 1, 1, figsize=(8, 2.6 + 1.8 * (len(panels) + 1)), sharex=True,
                             squeeze=False)
    controlled = solution(t)
    t_free, y_free = solution.uncontrolled(t)
    for ax, (x_name, _) in zip(axes[:, 0], panels):
        i = model.states.index(x_name)
        ax.plot(t_free, y_free[i], "--", lw=0.8, color="tab:gray", label="uncontrolled")
        if controlled is not None:
            ax.plot(t, controlled[i], lw=1.0, color="tab:blue",
                    label="controlled (re-simulated)" if solution.resimulated else "controlled (grid values)")
        scale = np.max(np.abs(controlled[i])) if controlled is not None else np.max(np.abs(y_free[i]))
        free = np.max(np.abs(y_free[i][np.isfinite(y_free[i])]), initial=0.0)
        if np.isfinite(scale) and scale > 0:
            # Both curves, but a growing uncontrolled run must not flatten the controlled one.
            limit = 1.08 * min(max(scale, free), 2.5 * scale)
            ax.set_ylim(-limit, limit)
        ax.set_ylabel(model.state_label(x_name))
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="k", lw=0.5)
    _input_panel(axes[-1, 0], solution, t)
    if len(model.inputs) > 1:
        axes[-1, 0].legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3, fontsize=8, frameon=False)
    axes[-1, 0].set_xlabel("t (s)")
    axes[0, 0].legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, fontsize=8, frameon=False)
    _suptitle(fig, _control_title(solution), 10)
    fig.tight_layout()
    return _finish(fig, path)


def plot_control_input(solution, path=None, *, t=None):
    """u(t) with its bounds."""
    plt = _pyplot()
    t = solution.default_times() if t is None else np.asarray(t, dtype=float)
    fig, ax = plt.subplots(figsize=(8, 3.2))
    _input_panel(ax, solution, t)
    ax.set_xlabel("t (s)")
    ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3, fontsize=8, frameon=False)
    _suptitle(fig, _control_title(solution), 10)
    fig.tight_layout()
    return _finish(fig, path)


def plot_lqr_comparison(comparison, path=None):
    """Optimal control against saturated LQR: displacements and inputs over the horizon."""
    plt = _pyplot()
    optimal, lqr = comparison["optimal"], comparison["lqr"]
    t = optimal.default_times()
    model = optimal.model
    panels = _panels(model)
    fig, axes = plt.subplots(len(panels) + 1, 1, figsize=(8, 2.6 + 1.8 * (len(panels) + 1)), sharex=True,
                             squeeze=False)
    y_opt, y_lqr = optimal(t), lqr(t)
    for ax, (x_name, _) in zip(axes[:, 0], panels):
        i = model.states.index(x_name)
        ax.plot(t, y_lqr[i], "--", lw=1.0, color="tab:orange", label=f"saturated LQR (cost {lqr.cost:.6g})")
        ax.plot(t, y_opt[i], lw=1.0, color="tab:blue", label=f"optimal control (cost {optimal.cost:.6g})")
        ax.set_ylabel(model.state_label(x_name))
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="k", lw=0.5)
    ax = axes[-1, 0]
    u_lqr = lqr.u(t)
    for k, name in enumerate(model.inputs):
        ax.plot(t, u_lqr[k], "--", lw=1.0, color="tab:orange" if k == 0 else "tab:brown", label="saturated LQR" if len(model.inputs) == 1 else f"saturated LQR {name}")
    _input_panel(ax, optimal, t, label="optimal")
    ax.set_xlabel("t (s)")
    ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=4, fontsize=8, frameon=False)
    axes[0, 0].legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, fontsize=8, frameon=False)
    _suptitle(fig, f"{optimal.title}\nsame objective, horizon and bounds; terminal cost, no terminal condition")
    fig.tight_layout()
    return _finish(fig, path)


def plot_design(result, path=None, *, points: int = 61):
    """The stability margin (largest real part of the eigenvalues) against the design parameters:
    a map for two, a curve for one, a curve per parameter through the optimum for more."""
    plt = _pyplot()
    names, lower, upper = result.names, result.lower, result.upper
    best = np.array([result.values[n] for n in names])
    evaluate = result.abscissa_function
    stopped = getattr(result, "time_limit_reached", False)
    found = "best so far" if stopped else "optimum"  # a search the time limit stopped found no optimum
    if len(names) == 2:
        xs, ys = np.linspace(lower[0], upper[0], points), np.linspace(lower[1], upper[1], points)
        Z = np.array([[evaluate(np.array([x, y])) for x in xs] for y in ys])
        fig, ax = plt.subplots(figsize=(6.4, 5.2))
        mesh = ax.pcolormesh(xs, ys, Z, shading="auto", cmap="RdBu_r",
                             vmin=-np.max(np.abs(Z)), vmax=np.max(np.abs(Z)))
        fig.colorbar(mesh, ax=ax, label="largest real part (1/s)")
        ax.contour(xs, ys, Z, levels=[0.0], colors="k", linewidths=1.2)
        if result.margin is not None:
            ax.contour(xs, ys, Z, levels=[result.margin], colors="k", linewidths=0.8, linestyles="--")
        ax.plot(*[result.baseline_values[n] for n in names], "o", color="tab:orange", label="given")
        # Unclipped: the optimum often sits on the box's edge or corner.
        ax.plot(best[0], best[1], "*", ms=14, color="gold", mec="k", label=f"{found} ({result.abscissa:.4g})",
                clip_on=False, zorder=5)
        ax.set_xlabel(result.model.state_label(names[0]))
        ax.set_ylabel(result.model.state_label(names[1]))
        ax.legend(fontsize=8, loc="upper right")
    else:
        amplitude = getattr(result, "objective", "abscissa") == "amplitude"
        rows = len(names) + (1 if amplitude and len(names) == 1 else 0)
        fig, axes = plt.subplots(rows, 1, figsize=(7, 3.0 * rows), squeeze=False, sharex=amplitude and len(names) == 1)
        if rows > len(names):
            _amplitude_panel(axes[0, 0], result)
            axes = axes[1:]
        for j, (ax, name) in enumerate(zip(axes[:, 0], names)):
            xs = np.linspace(lower[j], upper[j], points)
            values = []
            for x in xs:
                point = best.copy()
                point[j] = x
                values.append(evaluate(point))
            ax.plot(xs, values, color="tab:blue")
            ax.axhline(0.0, color="k", lw=0.8)
            if result.margin is not None:
                ax.axhline(result.margin, color="k", lw=0.8, ls="--")
            ax.plot(best[j], result.abscissa, "*", ms=12, color="gold", mec="k")
            ax.set_xlabel(result.model.state_label(name) + ("" if len(names) == 1 else f", others at the {found}"))
            ax.set_ylabel("largest real part (1/s)")
            ax.grid(alpha=0.3)
    _suptitle(fig, f"{result.model.name}: stability margin of the equilibrium over the design box\n"
                 "solid: 0 (stability boundary), dashed: required margin"
                 + ("; star: the best point when the time limit stopped the search (not verified)" if stopped else
                    ""), 10)
    fig.tight_layout()
    return _finish(fig, path)


def _amplitude_panel(ax, result):
    """Every orbit solve of an amplitude design: the cycle's amplitude, or a cross where it was quenched."""
    name = result.names[0]
    cycles = [(point[name], value) for point, value, kind in result.history if kind == "cycle"]
    quenched = [point[name] for point, value, kind in result.history if kind == "quenched"]
    if cycles:
        xs, ys = zip(*sorted(cycles))
        ax.plot(xs, ys, "o-", ms=4, color="tab:purple", label="limit-cycle amplitude")
    if quenched:
        ax.plot(quenched, [0.0] * len(quenched), "x", color="tab:green", ms=7, label="quenched (motion decays)")
    ax.set_ylabel("amplitude")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def plot_decay(result, path=None):
    """The verification run of a design: |x| of every mass over the whole simulation on a log scale,
    where a decay at rate σ is a straight line of slope σ."""
    plt = _pyplot()
    check = result.verification
    model = result.model
    fig, ax = plt.subplots(figsize=(8, 4.2))
    y_eq = np.array([check["equilibrium"][s] for s in model.states])[:, None]
    distance = check["y"] - y_eq
    for x_name, _ in _panels(model):
        i = model.states.index(x_name)
        ax.semilogy(check["t"], np.maximum(np.abs(distance[i]), 1e-300), lw=0.5, label=f"|{x_name} - {x_name}*|")
    t0 = check["t"][0]
    start = float(np.max(np.abs(distance[:, 0])))
    ax.semilogy(check["t"], start * np.exp(result.abscissa * (check["t"] - t0)), "k--", lw=0.9,
                label=f"exp({result.abscissa:.4g} t): the designed margin")
    floor = max(1e-16, 1e-12 * start)
    ax.set_ylim(floor, 10 * float(np.max(np.abs(distance))))
    # The run goes on long after the motion has decayed below the floor: the axis ends a little
    # after the last time any displacement is above it, and says so.
    positions = [model.states.index(x_name) for x_name, _ in _panels(model)]
    above = np.flatnonzero(np.any(np.abs(distance[positions]) > floor, axis=0))
    t_end = float(check["t"][-1])
    if above.size:
        shown = min(t_end, t0 + 1.1 * (float(check["t"][above[-1]]) - t0))
        if shown < 0.9 * t_end:
            ax.set_xlim(t0, shown)
            ax.text(0.01, 0.03, f"shown to t = {shown:.3g} s; the run goes on to {t_end:g} s, below {floor:.0e}",
                    transform=ax.transAxes, ha="left", va="bottom", fontsize=8, color="0.3")
    ax.set_xlabel("t (s)")
    units = {model.units.get(model.states[i]) for i in positions}
    unit = f" ({units.pop()})" if len(units) == 1 and None not in units else ""
    ax.set_ylabel(f"distance from the equilibrium{unit}")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    values = ", ".join(f"{k} = {v:.4g}" for k, v in result.values.items())
    _suptitle(fig, f"{model.name} with {values}: {check['message']}", 9)
    fig.tight_layout()
    return _finish(fig, path)
