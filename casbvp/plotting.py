"""Figures in the style of the thesis: x-t curves per mass and phase planes (v against x)."""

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
