"""What a reader of the figures sees: titles inside the figure, units on the axes where the model
knows them, shooting nodes that do not pass for data, curves smooth where they bend."""

import numpy as np
import pytest

import casbvp
from casbvp.plotting import _wrap, plot_phase, plot_times, plot_xt


@pytest.fixture(scope="module")
def relaxation_orbit():
    # mu = 10: x jumps between the branches in a small fraction of the period.
    return casbvp.periodic(casbvp.van_der_pol(), params={"mu": 10.0}, segments=120)


def test_titles_stay_inside_the_figure_in_balanced_lines(relaxation_orbit):
    lines = _wrap("2-DOF, damped, combination 3 (cubic springs, linear dampers), case a, Table 10 data set 1, "
                  "Table 9 conditions", 90)
    # Two lines of about equal length, not a full line and an orphaned "Table 9 conditions".
    assert len(lines) == 2 and abs(len(lines[0]) - len(lines[1])) <= 12
    fig = plot_phase(relaxation_orbit)  # one phase plane: the narrowest figure the project writes
    fig.canvas.draw()
    box = fig._suptitle.get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width


def test_units_where_the_model_knows_them():
    from casbvp.sweep import plot_map, sweep

    chain = sweep("table16-set3-comb1", ["c[1]=0:1:3", "beta[1]=0:1:3"], progress=False, workers=1)
    fig = plot_map(chain)
    ax, colorbar = fig.axes
    assert (ax.get_xlabel(), ax.get_ylabel(), colorbar.get_ylabel()) == ("c[1] (N·s/m)", "beta[1] (N·s/m)",
                                                                        "max_real_eig (1/s)")
    generic = sweep("van-der-pol", ["mu=0.5:1:2"], progress=False, workers=1)
    assert plot_map(generic).axes[0].get_xlabel() == "mu"  # a generic ODE's parameter has no unit to invent
    branch = casbvp.continuation(casbvp.load_system("hopf-2dof").model, "beta[1]", to=0.05, progress=False)
    fig = casbvp.plotting.plot_bifurcation(branch)
    assert fig.axes[0].get_ylabel() == "x1 (m)" and fig.axes[-1].get_xlabel() == "beta[1] (N·s/m)"


def test_shooting_nodes_do_not_pass_for_data(relaxation_orbit):
    few = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0}, segments=20)
    markers = {line.get_label(): line for line in plot_xt(few).axes[0].get_lines()}
    assert markers["shooting nodes"].get_marker() == "o" and markers["shooting nodes"].get_markersize() < 3
    labels = [line.get_label() for line in plot_xt(relaxation_orbit).axes[0].get_lines()]
    assert "shooting nodes" not in labels and "segment ends (120)" in labels


def test_curves_are_refined_where_they_bend(relaxation_orbit):
    t, y = plot_times(relaxation_orbit, rtol=5e-4)
    uniform = relaxation_orbit.default_times()
    assert t[0] == uniform[0] and t[-1] == uniform[-1] and np.all(np.diff(t) > 0) and t.size > uniform.size
    np.testing.assert_allclose(y, relaxation_orbit(t), rtol=0, atol=1e-12)

    def worst(t, y):  # midpoint distance from the chord, relative to each state's range
        middle = relaxation_orbit(0.5 * (t[:-1] + t[1:]))
        return float(np.max(np.abs(middle - 0.5 * (y[:, :-1] + y[:, 1:])) / np.ptp(y, axis=1)[:, None]))

    assert worst(t, y) <= 5e-4 < worst(uniform, relaxation_orbit(uniform))
