"""Figures in the style of the thesis: x-t curves per mass, phase planes (v against x), and the
comparison of several methods on one problem."""

from __future__ import annotations

import numpy as np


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


def plot_xt(solution, path=None, *, t=None):
    """One panel per mass: displacement against time over the whole horizon."""
    plt = _pyplot()
    t = solution.default_times() if t is None else np.asarray(t, dtype=float)
    y = solution(t)
    model = solution.model
    panels = _panels(model)
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.2 + 1.8 * len(panels)), sharex=True, squeeze=False)
    for ax, (x_name, _) in zip(axes[:, 0], panels):
        i = model.states.index(x_name)
        ax.plot(t, y[i], lw=0.9, color="tab:blue", label="trajectory")
        if solution.method != "simulate":
            ax.plot(solution.t_nodes, solution.y_nodes[i], ".", ms=3, color="tab:red", label="shooting nodes")
        ax.set_ylabel(model.state_label(x_name))
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="k", lw=0.5)
    axes[-1, 0].set_xlabel("t (s)")
    # Outside the axes, so it never hides the end of a curve.
    axes[0, 0].legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, fontsize=8, frameon=False)
    fig.suptitle(_title(solution), fontsize=10)
    fig.tight_layout()
    return _finish(fig, path)


def plot_phase(solution, path=None, *, t=None):
    """Phase plane of each mass: velocity against displacement, start and end marked."""
    plt = _pyplot()
    t = solution.default_times() if t is None else np.asarray(t, dtype=float)
    y = solution(t)
    model = solution.model
    pairs = list(model.pairs) or [(model.states[2 * j], model.states[2 * j + 1]) for j in range(model.n_states // 2)]
    fig, axes = plt.subplots(1, len(pairs), figsize=(4.2 * len(pairs), 4.0), squeeze=False)
    for ax, (x_name, v_name) in zip(axes[0], pairs):
        i, j = model.states.index(x_name), model.states.index(v_name)
        ax.plot(y[i], y[j], lw=0.8, color="tab:blue")
        ax.plot(y[i, 0], y[j, 0], "o", color="tab:green", ms=5, label=f"t = {t[0]:g} s")
        ax.plot(y[i, -1], y[j, -1], "s", color="tab:red", ms=5, label=f"t = {t[-1]:g} s")
        ax.set_xlabel(model.state_label(x_name))
        ax.set_ylabel(model.state_label(v_name))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(_title(solution), fontsize=10)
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
    ref_label = ("reference (given)" if reference.get("source") == "given" else
                 f"reference ({reference.get('method')}, {reference.get('integrator')} {reference.get('rtol'):g})")
    hidden = []
    largest = np.zeros(len(panels))  # per panel, the largest deviation drawn
    for k, record in enumerate(frame.to_dict("records")):
        y = data.samples.get(record["method"])
        error = record["error"]
        drawable = y is not None and bool(np.all(np.isfinite(y))) and (
            record["success"] or (error == error and error <= 1.0))  # error == error: not NaN
        if not drawable:
            hidden.append(f"{record['method']} ({record['status']})")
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
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    axes[0, 0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, fontsize=8, frameon=False)
    title = f"{data.title}\nmethods against the reference"
    if reference.get("success") is False:
        title += " (reference NOT available: errors not measured)"
    if hidden:
        title += "; not drawn: " + ", ".join(hidden)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _finish(fig, path)
