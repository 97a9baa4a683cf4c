"""OSQP iteration counts on a QP whose data grow with the state (dc_servo, output weight 5).

dc_servo:sine with the output weight raised from 0.1 to 5 runs away: from t ~ 10 s the applied
voltage sits at -220 V, the load turns at -1.07 rad/s and thetaM passes -1000 rad by t = 60 s,
with the soft shaft-torque bound active (slack ~1e-3). That is the true MPC solution (Clarabel
gives the same inputs), not a solver failure. OSQP 1.x's duality-gap test (on by default),
with eps_rel = 0, asked |gap| <= 1e-6 of a gap that grows with |x| and |y|; steps 496, 498 and
592 took 2525, 1525 and 200 000 iterations (the last 'solved_inaccurate' at max_iter), and a
600 s run took a median of 200 000 per step. The controller now terminates on the residuals
alone (solvers/linear/controller.py, module docstring).

Checked here, over 60 s: every step solved (no max_iter, no inaccurate status), a bound on the
iterations per step, and on formerly bad steps the applied input equal to Clarabel's solution
of the same QP (ctrl.qp at ctrl.last_theta). No wall-clock times are asserted.
"""

from __future__ import annotations

import clarabel
import numpy as np
import pytest
import scipy.sparse as sp

from solvers import apply_overrides, design, iter_closed_loop, load_problem

DURATION = 60.0
#: steps that took 1150, 2525, 1525 and 200 000 iterations with the duality-gap test
FORMERLY_BAD = (2, 496, 498, 592)
#: the soft bound's first activation (steps 2-3) is a near-degenerate QP (slack ~4e-7):
#: ADMM needs up to ~1200 iterations there; after the start-up the largest count is 275
MAX_ITER_START = 1500
MAX_ITER_AFTER = 600
START_STEPS = 10
U_ATOL = 1e-6 * 440.0  # V: 1e-6 of the input range (|V| <= 220)


@pytest.fixture(scope="module")
def run():
    problem = apply_overrides(
        load_problem("dc_servo:sine"),
        {"controller.weights.outputs": [5.0, 0.0], "simulation.duration": DURATION},
    )
    ctrl = design(problem)
    steps = []
    for s in iter_closed_loop(problem, controller=ctrl):
        steps.append(
            {
                "k": s.k,
                "u": np.array(s.u, float),
                "status": s.status,
                "iterations": int(s.iterations),
                "slack": float(s.info["slack_max"]),
                "theta": ctrl.last_theta.copy(),
                "y": np.array(s.y, float),
            }
        )
    return ctrl, steps


def _clarabel_u0(ctrl, theta: np.ndarray) -> tuple[np.ndarray, float]:
    """u_0 (raw units) and the slack of the controller's QP at theta, solved by Clarabel.

    QP: min 1/2 z'Pz + (Fq theta)'z  s.t.  lo + Lt theta <= A z <= hi + Lt theta, with the
    inputs scaled by their scale factors (z = Dz zs) as the controller does for OSQP."""
    qp = ctrl.qp
    lay = qp.layout
    m = ctrl.design.model
    dz = np.ones(lay.nz)
    dz[lay.u] = np.tile(m.input_scales[m.mv], len(ctrl.design.blocks))
    Dz = sp.diags(dz)
    P = sp.csc_matrix(sp.triu(Dz @ qp.P @ Dz))
    c = 1.0 / float(np.max(P.diagonal()[lay.u]))
    q = dz * (qp.Fq @ theta) * c
    A = sp.csr_matrix(qp.A @ Dz)
    b = qp.Lt @ theta
    lo, hi = qp.lo + b, qp.hi + b
    eq = lo == hi
    up = ~eq & (qp.hi < 1e20)
    dn = ~eq & (qp.lo > -1e20)
    G = sp.vstack([A[eq], A[up], -A[dn]]).tocsc()
    h = np.concatenate([hi[eq], hi[up], -lo[dn]])
    cones = [clarabel.ZeroConeT(int(eq.sum())), clarabel.NonnegativeConeT(int(up.sum() + dn.sum()))]
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-10
    sol = clarabel.DefaultSolver(sp.csc_matrix(P * c), q, G, h, cones, st).solve()
    assert str(sol.status) == "Solved", sol.status
    z = np.array(sol.x) * dz
    nmv = ctrl.design.nmv
    u0 = qp.U.Mz[:nmv] @ z + qp.U.Mt[:nmv] @ theta
    return np.asarray(u0).ravel(), float(z[lay.eps])


def test_runs_away_with_the_soft_bound_active(run) -> None:
    """The premise: the states grow (so the QP's data do) and the slack is active."""
    _, steps = run
    assert steps[-1]["y"][0] < -40.0  # thetaL, rad; the reference stays within +-pi
    assert all(steps[k]["slack"] > 1e-4 for k in FORMERLY_BAD[1:])


def test_every_step_solved(run) -> None:
    ctrl, steps = run
    statuses = {s["status"] for s in steps}
    assert statuses == {"solved"}, statuses
    assert max(s["iterations"] for s in steps) < ctrl.options.max_iter


def test_iterations_bounded(run) -> None:
    _, steps = run
    it = np.array([s["iterations"] for s in steps])
    assert it[:START_STEPS].max() <= MAX_ITER_START, it[:START_STEPS]
    worst = int(np.argmax(it[START_STEPS:])) + START_STEPS
    assert it[START_STEPS:].max() <= MAX_ITER_AFTER, (worst, it[worst])
    assert np.median(it) <= 250


@pytest.mark.parametrize("k", FORMERLY_BAD)
def test_inputs_match_clarabel(run, k: int) -> None:
    ctrl, steps = run
    st = steps[k]
    u0, eps = _clarabel_u0(ctrl, st["theta"])
    assert np.allclose(st["u"], u0, atol=U_ATOL, rtol=0.0), (st["u"], u0)
    assert st["slack"] == pytest.approx(eps, abs=1e-7)
