"""Models: the chain against the thesis's equations, named oscillators, the safe expression parser."""

import casadi as ca
import numpy as np
import pytest

import casbvp
from casbvp.models.expr import parse_expression


def rhs_at(model, y, p=None, t=0.0):
    p = model.param_values() if p is None else p
    u = np.zeros(len(model.inputs))
    return np.array(model.rhs_function(t, y, p, u)).reshape(-1)


def thesis_2dof(y, m1, m2, k1, k1p, k2, k2p, c1, c1p, c2, c2p, a1, a2, b1, b2, g1, g2):
    """Equations (3.13)-(3.16) of the thesis, written out literally."""
    y1, y2, y3, y4 = y
    F1 = a1 * y1 + b1 * y2 + g1 * y1**2 * y2
    F2 = a2 * y3 + b2 * y4 + g2 * y3**2 * y4
    dy2 = (F1 - (k1 * y1 + k1p * y1**3) - (c1 * y2 + c1p * y2 * y1**2)
           - (k2 * (y1 - y3) + k2p * (y1 - y3) ** 3) - (c2 * (y2 - y4) + c2p * (y2 - y4) * (y1 - y3) ** 2)) / m1
    dy4 = (F2 + (k2 * (y1 - y3) + k2p * (y1 - y3) ** 3) + (c2 * (y2 - y4) + c2p * (y2 - y4) * (y1 - y3) ** 2)) / m2
    return np.array([y2, dy2, y4, dy4])


def test_two_dof_chain_is_the_thesis_system():
    rng = np.random.default_rng(1)
    for _ in range(20):
        m = rng.uniform(1, 100, 2)
        k, k3, c, c3 = (rng.uniform(-1, 100, 2) for _ in range(4))
        alpha, beta, gamma = (rng.uniform(-1, 1, 2) for _ in range(3))
        model = casbvp.chain(m, k, k3, c, c3, alpha, beta, gamma)
        y = rng.normal(size=4)
        expected = thesis_2dof(y, m[0], m[1], k[0], k3[0], k[1], k3[1], c[0], c3[0], c[1], c3[1],
                               alpha[0], alpha[1], beta[0], beta[1], gamma[0], gamma[1])
        np.testing.assert_allclose(rhs_at(model, y), expected, rtol=1e-13, atol=1e-13)


def test_three_dof_chain_follows_the_element_rule():
    # Appendix C of the thesis lacks the third mass and drops a velocity factor in F1, F2: the
    # chain rule is the reference, written out by hand here.
    rng = np.random.default_rng(2)
    m = rng.uniform(1, 100, 3)
    k, k3, c, c3 = (rng.uniform(0, 50, 3) for _ in range(4))
    al, be, ga = (rng.uniform(-1, 1, 3) for _ in range(3))
    model = casbvp.chain(m, k, k3, c, c3, al, be, ga)
    x1, v1, x2, v2, x3, v3 = y = rng.normal(size=6)
    e1 = k[0] * x1 + k3[0] * x1**3 + c[0] * v1 + c3[0] * v1 * x1**2
    e2 = k[1] * (x2 - x1) + k3[1] * (x2 - x1) ** 3 + c[1] * (v2 - v1) + c3[1] * (v2 - v1) * (x2 - x1) ** 2
    e3 = k[2] * (x3 - x2) + k3[2] * (x3 - x2) ** 3 + c[2] * (v3 - v2) + c3[2] * (v3 - v2) * (x3 - x2) ** 2
    F = [al[i] * xi + be[i] * vi + ga[i] * xi**2 * vi for i, (xi, vi) in enumerate(((x1, v1), (x2, v2), (x3, v3)))]
    expected = [v1, (F[0] - e1 + e2) / m[0], v2, (F[1] - e2 + e3) / m[1], v3, (F[2] - e3) / m[2]]
    np.testing.assert_allclose(rhs_at(model, y), expected, rtol=1e-13, atol=1e-13)


def test_chain_names_aliases_and_inputs():
    model = casbvp.chain([1.0, 2.0, 3.0], k=10.0, inputs=[2])
    assert model.states == ("x1", "v1", "x2", "v2", "x3", "v3")
    assert model.state_index("y4") == model.state_index("v2") == 3
    assert "k3[2]" in model.param_names and "gamma[3]" in model.param_names
    assert model.inputs == ("u2",)
    y = np.zeros(6)
    dy = np.array(model.rhs_function(0.0, y, model.param_values(), [4.0])).reshape(-1)
    assert dy[3] == pytest.approx(4.0 / 2.0)  # the input force accelerates mass 2 only
    assert dy[1] == 0.0 and dy[5] == 0.0


def test_ad_jacobian_matches_finite_differences():
    model = casbvp.chain([10.0, 20.0], [100.0, 50.0], k3=[0.3, 0.5], c=[0.1, 2.0], c3=[0.01, 0.02],
                         alpha=[0.2, 0.1], beta=[0.3, 0.2], gamma=[0.01, 0.02])
    y = np.array([0.3, -0.2, 0.5, 0.1])
    J = model.jacobian(0.0, y, model.param_values())
    h = 1e-6
    fd = np.column_stack([(rhs_at(model, y + h * e) - rhs_at(model, y - h * e)) / (2 * h) for e in np.eye(4)])
    np.testing.assert_allclose(J, fd, rtol=1e-7, atol=1e-9)


def test_named_oscillators():
    x, v = 0.5, -0.3
    assert rhs_at(casbvp.van_der_pol(2.0), [x, v]) == pytest.approx([v, 2.0 * (1 - x**2) * v - x])
    assert rhs_at(casbvp.rayleigh(2.0), [x, v]) == pytest.approx([v, 2.0 * (1 - v**2 / 3) * v - x])
    duffing = casbvp.duffing(delta=0.1, alpha=-1.0, beta=1.0, gamma=0.3, omega=1.2)
    t = 0.7
    assert rhs_at(duffing, [x, v], t=t) == pytest.approx([v, 0.3 * np.cos(1.2 * t) - 0.1 * v + x - x**3])


def test_string_rhs_equals_callable_rhs():
    text = casbvp.Model(["x", "v"], {"x": "v", "v": "mu*(1 - x^2)*v - x + 0.1*sin(t)"}, {"mu": 1.5})
    func = casbvp.Model(["x", "v"], lambda t, y, p: [y["v"], p["mu"] * (1 - y["x"] ** 2) * y["v"] - y["x"] + 0.1 * ca.sin(t)],
                        {"mu": 1.5})
    for y, t in (([0.3, 0.2], 0.0), ([-1.0, 2.0], 1.3)):
        assert rhs_at(text, y, t=t) == pytest.approx(rhs_at(func, y, t=t), rel=1e-14)


@pytest.mark.parametrize("text, value", [
    ("2^3", 8.0), ("2**3", 8.0), ("-x + 3*x", 4.0), ("max(x, 5) - min(x, 5)", 3.0), ("abs(-x)", 2.0),
    ("sqrt(x*8)", 4.0), ("exp(log(x))", 2.0), ("tanh(0) + cosh(0) + sinh(0) + sign(-x)", 0.0), ("(x + 1) / 3", 1.0),
])
def test_expression_values(text, value):
    x = ca.SX.sym("x")
    expr = parse_expression(text, {"x": x})
    assert float(ca.Function("f", [x], [expr])(2.0)) == pytest.approx(value)


@pytest.mark.parametrize("text, token", [
    ("__import__('os')", "__import__"), ("x.real", "x.real"), ("x[0]", "x[0]"), ("y + 1", "'y'"),
    ("open('f')", "open"), ("x if x else 1", "x if x else 1"), ("lambda: 1", "lambda"), ("x < 1", "x < 1"),
    ("'text'", "text"), ("sin(x, x)", "sin() takes 1"), ("sin", "must be called"), ("(x", "cannot parse"),
])
def test_expression_rejections_name_the_token(text, token):
    with pytest.raises(casbvp.ExpressionError) as err:
        parse_expression(text, {"x": ca.SX.sym("x")}, where="model.rhs.v")
    message = str(err.value)
    assert token in message and "model.rhs.v" in message and "\n" not in message
