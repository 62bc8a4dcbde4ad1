"""Parameters of a self-excited 2-DOF chain from a noisy response: casbvp.fit (multiple shooting,
generalized Gauss-Newton) against single shooting (scipy least_squares over solve_ivp).

The truth: masses and springs 1, linear dampers 0.05 (known), the self-excited force
beta[1]·v1 = 0.2·v1 on mass 1, a nonlinear force gamma[2]·x2²·v2 = -0.1·x2²·v2 on mass 2 and cubic
dampers c3 = (0.5, 0.3), started at x1 = 0.2 and growing towards its limit cycle.  The displacements
x1, x2 are sampled every 0.05 s over 100 s with 1 % noise (of each one's largest value, Gaussian,
one seed per draw); velocities are not measured.

1. **Coverage.**  casbvp.fit of beta[1], gamma[2], c3[1], c3[2] (and the initial state) over
   ``--draws`` noise draws from a start 20 % off the truth (signs drawn per draw): in how many draws
   each true value lies in its 95 % confidence interval, and in how many all four do; single shooting
   from the same starts over the first ``--ss-draws`` draws, with its success rate and time.
2. **How far the start may be.**  For each factor f in ``--starts``, ``--start-draws`` starts
   ``truth·(1 + f·s)`` (random signs s, clipped to the bounds) for casbvp (Gauss-Newton, and IPOPT
   with max_iter 200) and single shooting, on the four
   damping-type parameters, and again with the stiffness k[2] estimated too (it sets the
   frequencies, so a wrong start puts the simulated response out of phase with the data).

A fit succeeds when its method says it converged and every true value lies in its 95 % interval.
Single shooting is what a user would write: the same numbers, a NumPy right-hand side, DOP853 at
rtol 1e-8 / atol 1e-10, ``least_squares`` (trf, finite-difference Jacobian, ``x_scale="jac"``) on
(y(a), p) with the same bounds; y(a) starts from the data (x from the first sample, v from the same
smoothed derivative casbvp starts its nodes from), its covariance from the final Jacobian.

Run from the repository root (about half an hour on a loaded 2-core machine with the defaults):
    .venv/bin/python benchmarks/bench_fit.py [--draws 100] [--ss-draws 20] [--json results.json]
"""

from __future__ import annotations

import os

# One BLAS thread: the reduced Jacobians are 4000 x 9; threads only spin against other processes.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from scipy import special  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

import casbvp  # noqa: E402
from casbvp.fit import _derivative  # noqa: E402

K = [1.0, 1.0]
C = [0.05, 0.05]
TRUTH = {"beta[1]": 0.2, "gamma[2]": -0.1, "c3[1]": 0.5, "c3[2]": 0.3, "k[2]": 1.0}
BOUNDS = {"beta[1]": (0.0, 1.0), "gamma[2]": (-2.0, 2.0), "c3[1]": (0.0, 5.0), "c3[2]": (0.0, 5.0), "k[2]": (0.1, 10.0)}
DAMPING = ["beta[1]", "gamma[2]", "c3[1]", "c3[2]"]
WITH_STIFFNESS = [*DAMPING, "k[2]"]
Y0 = [0.2, 0.0, 0.0, 0.0]
T = np.linspace(0.0, 100.0, 2001)
NOISE = 0.01

MODEL = casbvp.chain(m=[1.0, 1.0], k=K, c=C, c3=[TRUTH["c3[1]"], TRUTH["c3[2]"]], beta=[TRUTH["beta[1]"], 0.0],
                     gamma=[0.0, TRUTH["gamma[2]"]])


def response() -> np.ndarray:
    """The true states at T, from RK8 at a step of 0.01 s (its error ~1e-12, far below the noise)."""
    sim = casbvp.simulate(MODEL, Y0, (T[0], T[-1]), integrator="rk8", step=0.01, segments=len(T) - 1)
    return sim(T)


def measurements(Y: np.ndarray, draw: int) -> pd.DataFrame:
    rng = np.random.default_rng(1000 + draw)
    sigma = NOISE * np.abs(Y[[0, 2]]).max(axis=1)
    return pd.DataFrame({"t": T, "x1": Y[0] + sigma[0] * rng.standard_normal(T.size),
                         "x2": Y[2] + sigma[1] * rng.standard_normal(T.size)})


def start_values(names, factor: float, seed: int) -> dict:
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=len(names))
    return {k: float(np.clip(TRUTH[k] * (1 + factor * s), *BOUNDS[k])) for k, s in zip(names, signs)}


def covered(estimates: dict, ci: dict) -> dict:
    return {k: bool(ci[k][0] < TRUTH[k] < ci[k][1]) for k in estimates}


def fit_casbvp(data, names, start, method="gauss-newton") -> dict:
    started = time.perf_counter()
    result = casbvp.fit(MODEL, data, {k: BOUNDS[k] for k in names}, params=start, method=method,
                        max_iter=50 if method == "gauss-newton" else 200)
    seconds = time.perf_counter() - started
    inside = covered(result.estimates, result.ci)
    return {"converged": result.success, "covered": inside, "success": result.success and all(inside.values()),
            "seconds": seconds, "estimates": result.estimates, "std_errors": result.std_errors,
            "status": result.status.value,
            "cost": 0.5 * float((result.residuals[["x1", "x2"]].to_numpy() ** 2).sum())}


def _rhs(t, y, beta1, gamma2, c31, c32, k2):
    x1, v1, x2, v2 = y
    e1 = K[0] * x1 + C[0] * v1 + c31 * v1 * x1**2
    dx, dv = x2 - x1, v2 - v1
    e2 = k2 * dx + C[1] * dv + c32 * dv * dx**2
    return [v1, beta1 * v1 - e1 + e2, v2, gamma2 * x2**2 * v2 - e2]


def fit_single_shooting(data, names, start) -> dict:
    d = data[["x1", "x2"]].to_numpy().T
    dt = T[1] - T[0]
    omega = MODEL.fastest_rate(0.0, np.zeros(4), MODEL.param_values())[0]
    y0 = [d[0, 0], _derivative(d[0], dt, omega)[0], d[1, 0], _derivative(d[1], dt, omega)[0]]
    params = dict(TRUTH)  # the parameters not estimated are known

    def residual(z):
        params.update(zip(names, z[4:]))
        solution = solve_ivp(_rhs, (T[0], T[-1]), z[:4], t_eval=T, method="DOP853", rtol=1e-8, atol=1e-10,
                             args=tuple(params[k] for k in WITH_STIFFNESS))
        if not solution.success or solution.y.shape[1] != T.size:
            return np.full(2 * T.size, 1e3)  # a blow-up: a large residual, as a user would return
        return np.concatenate([solution.y[0] - d[0], solution.y[2] - d[1]])

    z0 = np.concatenate([y0, [start[k] for k in names]])
    lower = np.concatenate([np.full(4, -np.inf), [BOUNDS[k][0] for k in names]])
    upper = np.concatenate([np.full(4, np.inf), [BOUNDS[k][1] for k in names]])
    started = time.perf_counter()
    ls = least_squares(residual, z0, bounds=(lower, upper), x_scale="jac")
    seconds = time.perf_counter() - started
    dof = ls.fun.size - ls.x.size
    variance = 2 * ls.cost / dof
    try:
        cov = variance * np.linalg.inv(ls.jac.T @ ls.jac)
        se = np.sqrt(np.diag(cov))[4:]
    except np.linalg.LinAlgError:
        se = np.full(len(names), np.nan)
    q = special.stdtrit(dof, 0.975)
    estimates = dict(zip(names, ls.x[4:].tolist()))
    ci = {k: (v - q * s, v + q * s) for k, v, s in zip(names, ls.x[4:], se)}
    inside = covered(estimates, ci)
    return {"converged": bool(ls.status > 0), "covered": inside, "success": bool(ls.status > 0 and all(inside.values())),
            "seconds": seconds, "estimates": estimates, "std_errors": dict(zip(names, se.tolist())),
            "status": int(ls.status), "cost": float(ls.cost),
            "evaluations": int(ls.nfev)}


def summary(runs: list[dict]) -> dict:
    return {"runs": len(runs), "success": sum(r["success"] for r in runs),
            "converged": sum(r["converged"] for r in runs),
            "median_seconds": float(np.median([r["seconds"] for r in runs])) if runs else math.nan,
            "total_seconds": float(sum(r["seconds"] for r in runs))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--draws", type=int, default=100, help="noise draws for casbvp's coverage")
    parser.add_argument("--ss-draws", type=int, default=20, help="of them, draws also fitted by single shooting")
    parser.add_argument("--starts", default="0.25,0.5,1,2", help="start factors f of the second study")
    parser.add_argument("--start-draws", type=int, default=4, help="starts (and noise draws) per factor")
    parser.add_argument("--json", help="write every run to this file")
    args = parser.parse_args()
    print(f"load average at start {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    Y = response()
    record = {"coverage": {"casbvp": [], "single_shooting": []}, "starts": []}

    print(f"\n## Coverage: {len(DAMPING)} parameters, {args.draws} noise draws, starts 20 % off\n")
    for draw in range(args.draws):
        data = measurements(Y, draw)
        start = start_values(DAMPING, 0.2, draw)
        record["coverage"]["casbvp"].append(fit_casbvp(data, DAMPING, start))
        if draw < args.ss_draws:
            record["coverage"]["single_shooting"].append(fit_single_shooting(data, DAMPING, start))
    for method, runs in record["coverage"].items():
        if not runs:
            continue
        s = summary(runs)
        per = {k: sum(r["covered"][k] for r in runs) for k in DAMPING}
        print(f"{method}: {s['success']}/{s['runs']} succeeded (converged {s['converged']}); true value in its 95 % "
              f"interval: " + ", ".join(f"{k} {v}/{s['runs']}" for k, v in per.items())
              + f"; median {s['median_seconds']:.2f} s per fit, {s['total_seconds']:.0f} s in all")
    runs = record["coverage"]["casbvp"]
    if len(runs) > 1:
        print("spread of casbvp's estimates over the draws against their standard errors: "
              + ", ".join(f"{k} sd {np.std([r['estimates'][k] for r in runs], ddof=1):.2g} / median se "
                          f"{np.median([r['std_errors'][k] for r in runs]):.2g}" for k in DAMPING))
    pairs = list(zip(record["coverage"]["casbvp"], record["coverage"]["single_shooting"]))
    if pairs:
        same = sum(all(abs(a["estimates"][k] - b["estimates"][k]) <= 1e-3 * abs(TRUTH[k]) for k in DAMPING)
                   for a, b in pairs)
        print(f"single shooting reached casbvp's estimates (to 0.1 % of the true values) in {same}/{len(pairs)} draws")

    factors = [float(f) for f in args.starts.split(",") if f.strip()]
    print("\n## How far the start may be: truth·(1 + f·s), random signs s\n")
    print("| parameters | f | casbvp success | median s | casbvp ipopt success | median s | single shooting success "
          "| median s |")
    print("|---|---|---|---|---|---|---|---|")
    for label, names in (("beta[1], gamma[2], c3[1], c3[2]", DAMPING), ("... and k[2]", WITH_STIFFNESS)):
        for f in factors:
            ms, ip, ss = [], [], []
            for j in range(args.start_draws):
                data = measurements(Y, 500 + j)
                start = start_values(names, f, 10_000 + 100 * j + int(10 * f))
                ms.append(fit_casbvp(data, names, start))
                ip.append(fit_casbvp(data, names, start, method="ipopt"))
                ss.append(fit_single_shooting(data, names, start))
                record["starts"].append({"names": names, "factor": f, "start": start, "casbvp": ms[-1],
                                         "casbvp_ipopt": ip[-1], "single_shooting": ss[-1]})
            a, i, b = summary(ms), summary(ip), summary(ss)
            print(f"| {label} | {f:g} | {a['success']}/{a['runs']} | {a['median_seconds']:.2f} | "
                  f"{i['success']}/{i['runs']} | {i['median_seconds']:.2f} | "
                  f"{b['success']}/{b['runs']} | {b['median_seconds']:.1f} |", flush=True)
    print(f"\nload average at end {os.getloadavg()[0]:.1f}")
    if args.json:
        with open(args.json, "w") as file:
            json.dump(record, file, indent=1)


if __name__ == "__main__":
    main()
