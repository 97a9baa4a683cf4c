"""The OSQP and LP controllers in closed loop: Toolbox features, estimation, live updates."""

import control
import numpy as np
import pytest

from problems import library_names
from solvers import ProblemError, apply_overrides, closed_loop, design, iter_closed_loop, load_problem, metrics
from solvers.errors import RuntimeUpdateError
from solvers.linear import as_lti, problem_from_statespace, unconstrained_gain

ALL_REFS = [
    f"{n}:{v}" if v else n
    for n in library_names()
    if load_problem(n).kind == "linear"
    for v in [None, *load_problem(n).variants]
]


@pytest.mark.parametrize("ref", ALL_REFS)
def test_every_linear_library_problem_runs_to_the_end(ref):
    p = load_problem(ref)
    assert p.source, f"{ref} must say where it comes from"
    traj = closed_loop(p)
    assert traj.n == round(p.simulation.duration / p.controller.ts)
    assert all(s in ("solved", "solved_inaccurate") for s in traj.status), set(traj.status)
    assert np.all(np.isfinite(traj.u)) and np.all(np.isfinite(traj.x_final))
    m = metrics(traj)
    assert m["max_violation"] is not None and m["max_violation"] < 0.1


def test_dc_servo_overshoots_near_four_seconds_with_saturated_voltage():
    traj = closed_loop("dc_servo")
    k = int(np.argmax(traj.y[:, 0]))
    assert traj.y[k, 0] > np.pi and 3.5 <= traj.t[k] <= 4.5
    assert np.max(traj.u) == pytest.approx(220.0, abs=1e-4)
    assert np.max(np.abs(traj.u)) <= 220.0 + 1e-6
    # the torque bound is soft and only on prediction steps 1-3, yet it holds here
    assert np.max(np.abs(traj.y[:, 1])) <= 78.5398 * (1 + 1e-3)
    assert abs(traj.y[-1, 0] - np.pi) < 0.01


def test_hard_bounds_hold_in_closed_loop():
    for ref, lo, hi in [("tracking_example:input_bounds", 0.8, 1.2), ("afti16", -25, 25)]:
        traj = closed_loop(ref)
        assert traj.u.min() >= lo - 1e-6 and traj.u.max() <= hi + 1e-6, ref
    traj = closed_loop("tracking_example:rate_bounds")
    du = np.diff(np.vstack([[0.0], traj.u]), axis=0)
    assert np.max(np.abs(du)) <= 0.2 + 1e-6
    assert np.max(np.abs(du)) > 0.19  # the bound is active


def _offset_problem(extra=None):
    return apply_overrides(
        load_problem("tracking_example"),
        {
            "controller.estimator": {"type": "kalman"},
            "simulation.input_disturbances": {"u": {"type": "step", "value": 0.3, "time": 10.0}},
            "simulation.duration": 60.0,
            **(extra or {}),
        },
    )


def test_output_integrators_remove_the_offset_of_an_input_disturbance():
    traj = closed_loop(_offset_problem())
    assert abs(traj.y[-1, 0] - 1.0) < 1e-4
    # without integrators the same disturbance leaves an offset
    traj0 = closed_loop(_offset_problem({"controller.estimator": {"type": "kalman", "output_integrators": False}}))
    assert abs(traj0.y[-1, 0] - 1.0) > 0.05
    # and so does full-state feedback of the (disturbed) plant
    traj1 = closed_loop(_offset_problem({"controller.estimator": {"type": "full_state"}}))
    assert abs(traj1.y[-1, 0] - 1.0) > 0.05


def test_as_lti_has_a_pole_at_one_with_integrators():
    poles = control.poles(as_lti(_offset_problem()))
    assert np.min(np.abs(poles - 1.0)) < 1e-8
    poles0 = control.poles(
        as_lti(_offset_problem({"controller.estimator": {"type": "kalman", "output_integrators": False}}))
    )
    assert np.min(np.abs(poles0 - 1.0)) > 1e-3


def test_as_lti_reproduces_the_unconstrained_closed_loop():
    """Drive the LTI controller and the MPC controller with the same measurements."""
    p = _offset_problem({"simulation.duration": 10.0})
    lti = as_lti(p)
    A, B, C, D = (np.asarray(m) for m in (lti.A, lti.B, lti.C, lti.D))
    traj = closed_loop(p)
    xc = np.zeros(A.shape[0])
    for k in range(traj.n):
        w = np.concatenate([traj.meas[k], traj.ref[k]])
        u = C @ xc + D @ w
        np.testing.assert_allclose(u, traj.u[k], atol=2e-5)
        xc = A @ xc + B @ w


def test_dc_servo_estimator_skips_the_undetectable_integrator():
    """The servo integrates already; an integrator on thetaL would be unobservable."""
    ctrl = design(load_problem("dc_servo"))
    assert len(ctrl.estimator.integrators) == 0
    assert len(design(load_problem("tracking_example").model_copy()).estimator.integrators) == 0
    ctrl = design(_offset_problem())
    assert list(ctrl.estimator.integrators) == [0]


def test_unconstrained_osqp_solution_equals_the_condensed_optimum():
    p = load_problem("tracking_example")
    K, sl = unconstrained_gain(p)
    ctrl = design(p)
    for s in iter_closed_loop(p, controller=ctrl):
        np.testing.assert_allclose(s.u, K @ ctrl.last_theta, atol=1e-6)


def _run_with(ctrl, p, steps, meas_seq=None):
    out = []
    loop = iter_closed_loop(p, controller=ctrl)
    for k, s in enumerate(loop):
        out.append(s)
        if k + 1 >= steps:
            break
    return out


def test_update_equals_a_controller_built_with_the_new_weight():
    p = load_problem("dc_servo")
    new = {"controller.weights.input_rates": [0.5], "controller.weights.outputs": [0.2, 0.01]}
    a = design(p)
    samples = _run_with(a, p, 15)
    assert a.update(new) == {"rebuilt": False}
    b = design(apply_overrides(p, new))
    b.set_state(a.state())
    rng = np.random.default_rng(1)
    for k in range(25):
        meas = np.array([samples[-1].meas[0] + 0.1 * k + 0.01 * rng.normal()])
        ra = a.step(1.5 + 0.1 * k, meas, np.array([np.pi, 0.0]))
        rb = b.step(1.5 + 0.1 * k, meas, np.array([np.pi, 0.0]))
        np.testing.assert_allclose(ra.u, rb.u, atol=1e-6 * 440)
        assert ra.info.get("rebuilt") is None


def test_update_of_bounds_and_a_zero_weight_keeps_the_setup():
    p = load_problem("dc_servo")
    a = design(p)
    _run_with(a, p, 5)
    solver = a.solver
    assert a.update({"controller.bounds.inputs.V.max": 100.0, "controller.weights.inputs": [0.05]}) == {
        "rebuilt": False
    }
    assert a.solver is solver
    r = a.step(0.5, np.array([0.1]), np.array([np.pi, 0.0]))
    assert r.u[0] <= 100.0 + 1e-6
    # a new bounded signal needs new rows: set up again, and say so
    assert a.update({"controller.bounds.input_rates": {"V": {"min": -10, "max": 10}}}) == {"rebuilt": True}
    r = a.step(0.6, np.array([0.1]), np.array([np.pi, 0.0]))
    assert r.info["rebuilt"] == 1.0 and abs(r.u[0] - a.state()["u_prev"][0]) < 1e-9


def test_update_refuses_structural_paths():
    a = design(load_problem("dc_servo"))
    with pytest.raises(RuntimeUpdateError) as err:
        a.update({"controller.horizon": 20, "controller.weights.input_rates": [1.0]})
    assert err.value.issues[0][0] == "controller.horizon"
    with pytest.raises(ProblemError) as err:
        a.update({"controller.weights.input_rates": [1.0, 2.0]})
    assert err.value.issues[0][0] == "controller.weights.input_rates"
    # nothing was applied
    assert a.problem.controller.weights.input_rates == [0.1]


def test_infeasible_step_falls_back_to_the_shifted_plan():
    p = load_problem("double_integrator:state_constraint")
    ctrl = design(p)
    r0 = ctrl.step(0.0, np.array([1.0, 0.0]), np.zeros(1))
    assert r0.status == "solved"
    plan = r0.predicted_u.copy()
    # x2 = -5 cannot reach x2 >= -1 in one step with |u| <= 1: infeasible hard constraint
    r1 = ctrl.step(1.0, np.array([0.0, -5.0]), np.zeros(1))
    assert r1.status == "fallback" and r1.info["fallback"] == 1.0
    assert r1.info["fallback_reason_infeasible"] == 1.0
    np.testing.assert_allclose(r1.u, plan[1])
    # and the loop goes on
    r2 = ctrl.step(2.0, np.array([0.0, 0.0]), np.zeros(1))
    assert r2.status == "solved"


def test_lp_mpc_runs_the_double_integrator_within_bounds():
    for norm in ("inf", "1"):
        p = apply_overrides(load_problem("double_integrator:lp"), {"controller.solver_options": {"norm": norm}})
        traj = closed_loop(p)
        assert set(traj.status) == {"solved"}
        assert np.max(np.abs(traj.u)) <= 1.0 + 1e-9
        assert np.linalg.norm(traj.x_final) < 1e-6  # it regulates to the origin
        if norm == "inf":
            assert np.any(np.abs(traj.u) > 0.999)  # the bound is active


def test_lp_mpc_with_the_state_constraint():
    p = apply_overrides(load_problem("double_integrator:state_constraint"), {"controller.solver": "lp"})
    traj = closed_loop(p)
    assert traj.x[:, 1].min() >= -1.0 - 1e-9
    assert np.max(np.abs(traj.u)) <= 1.0 + 1e-9


def test_lp_refuses_an_lqr_terminal_cost():
    with pytest.raises(ProblemError, match="LQR terminal cost is quadratic"):
        design(apply_overrides(load_problem("double_integrator:lqr_terminal"), {"controller.solver": "lp"}))


def test_move_blocking_holds_inputs_after_m():
    ctrl = design(load_problem("dc_servo"))  # m = 2
    r = ctrl.step(0.0, np.zeros(1), np.array([np.pi, 0.0]))
    assert np.allclose(r.predicted_u[1:], r.predicted_u[1]) and not np.allclose(r.predicted_u[0], r.predicted_u[1])


def test_input_delay_is_absorbed_and_still_tracks():
    base = closed_loop("mass_spring")
    delayed = closed_loop("mass_spring:delay")
    assert delayed.x.shape[1] == base.x.shape[1] + 2
    # the position answers two samples later, then both settle on the reference
    k_b = np.argmax(np.abs(base.y[:, 0]) > 1e-3)
    k_d = np.argmax(np.abs(delayed.y[:, 0]) > 1e-3)
    assert k_d - k_b == 2
    assert abs(delayed.y[-1, 0] - 1.0) < 0.02


def test_preview_acts_before_the_reference_and_disturbance_steps():
    held = closed_loop("mass_spring")
    prev = closed_loop("mass_spring:preview")
    k1 = int(round(1.0 / 0.1))
    assert np.all(np.abs(held.u[:k1]) < 1e-9) and np.max(np.abs(prev.u[:k1])) > 0.1
    # the measured disturbance (1 N from t = 5 s) is anticipated only with preview
    k5 = int(round(5.0 / 0.1))
    assert np.ptp(held.u[k5 - 10 : k5]) < 1e-3 and np.ptp(prev.u[k5 - 10 : k5]) > 0.05
    assert metrics(prev)["cost"] < 0.5 * metrics(held)["cost"]
    assert abs(prev.y[-1, 0] - 1) < 1e-3 and abs(held.y[-1, 0] - 1) < 1e-3


def test_measurement_noise_is_seeded():
    over = {"simulation.noise": {"std": {"pos": 0.01}, "seed": 3}}
    a = closed_loop(apply_overrides(load_problem("mass_spring"), over))
    b = closed_loop(apply_overrides(load_problem("mass_spring"), over))
    np.testing.assert_array_equal(a.meas, b.meas)
    assert np.std(a.meas[:, 0] - a.y[:, 0]) == pytest.approx(0.01, rel=0.3)


def test_plant_mismatch():
    p = load_problem("tracking_example")
    A = [[0.0, 1.0], [-1.2, -0.4]]  # a stiffer plant than the model 1/(s^2 + 0.4 s + 1)
    ss = control.tf2ss(control.tf([1.0], [1.0, 0.4, 1.0]))
    q = apply_overrides(
        p,
        {
            "simulation.plant": {"type": "linear", "A": A, "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]},
            "controller.estimator": {"type": "kalman"},
            "simulation.duration": 40.0,
        },
    )
    traj = closed_loop(q)
    assert traj.names["states"] == ["xp1", "xp2"]
    assert abs(traj.y[-1, 0] - 1.0) < 1e-3  # offset-free despite the mismatch
    assert ss.A.shape == (2, 2)


def test_problem_from_statespace():
    sys = control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]])
    p = problem_from_statespace(
        sys,
        ts=0.1,
        horizon=15,
        weights={"outputs": [1.0], "input_rates": [0.1]},
        bounds={"inputs": {"u0": {"min": -1, "max": 1}}},
        simulation={"duration": 8.0, "references": {"y0": 1.0}},
    )
    assert p.model.inputs[0].name == "u0" and p.controller.horizon == 15
    traj = closed_loop(p)
    assert abs(traj.y[-1, 0] - 1.0) < 0.02 and np.max(np.abs(traj.u)) <= 1 + 1e-9
    sysd = sys.sample(0.5)
    q = problem_from_statespace(sysd)
    assert q.model.time == "discrete" and q.controller.ts == 0.5
    with pytest.raises(ProblemError, match="needs ts"):
        problem_from_statespace(sys)


def test_trajectory_round_trips_through_json():
    import json

    from solvers import Trajectory

    traj = closed_loop("dc_servo")
    d = json.loads(json.dumps(traj.to_dict(), allow_nan=False))
    back = Trajectory.from_dict(d)
    np.testing.assert_array_equal(back.u, traj.u)
    np.testing.assert_array_equal(back.predicted_x, traj.predicted_x)
    assert back.status == traj.status and back.names == traj.names
    assert traj.x.shape == (traj.n, 4) and traj.predicted_x.shape == (traj.n, 11, 4)


def test_kalman_gain_is_the_current_form_of_dlqe():
    ctrl = design(_offset_problem())
    est = ctrl.estimator
    L, P, _ = control.dlqe(est.Aa, np.eye(est.na), est.Ca, est.P * 0 + _noise_cov(est), _meas_cov(ctrl))
    np.testing.assert_allclose(est.Aa @ est.M, L, rtol=1e-8, atol=1e-12)  # L = A M (predictor = A x filtered)
    assert np.all(np.abs(np.linalg.eigvals(est.Aa - L @ est.Ca)) < 1)


def _noise_cov(est):
    m = est.model
    G = np.zeros((est.na, len(m.mv) + len(est.integrators)))
    G[: est.n, : len(m.mv)] = m.B[:, m.mv] * m.input_scales[m.mv]
    G[est.n :, len(m.mv) :] = np.diag(m.output_scales[est.integrators])
    return G @ G.T + 1e-10 * np.eye(est.na)


def _meas_cov(ctrl):
    m = ctrl.model
    return np.diag(m.output_scales[m.measured] ** 2)


def test_mixed_constraint_holds_over_the_prediction():
    # u + y <= 0.5 on every prediction step (u(j) with y(j), u(N) held at u(N-1))
    p = apply_overrides(
        load_problem("tracking_example"),
        {
            "controller.mixed_constraints": [{"inputs": {"u": 1.0}, "outputs": {"y": 1.0}, "max": 1.5}],
            "simulation.duration": 15.0,
        },
    )
    ctrl = design(p)
    C = ctrl.model.C
    worst = -np.inf
    for s in iter_closed_loop(p, controller=ctrl):
        y_pred = s.predicted_x[1:] @ C.T
        u_pred = np.vstack([s.predicted_u[1:], s.predicted_u[-1:]])  # u(j), j = 1..N
        worst = max(worst, float(np.max(u_pred[:, 0] + y_pred[:, 0])))
        assert s.status == "solved"
    assert worst <= 1.5 + 1e-5 and worst > 1.49  # active, and respected
    free = closed_loop(apply_overrides(p, {"controller.mixed_constraints": []}))
    assert np.max(free.u[:, 0] + free.y[:, 0]) > 1.6


def test_soft_output_bound_with_larger_ecr_gives_way_more():
    base = {
        "controller.bounds.outputs": {"attack": {"min": -0.5, "max": 0.5, "soft": True, "ecr": 1.0}},
        "simulation.duration": 3.0,
    }
    hard_ish = metrics(closed_loop(apply_overrides(load_problem("afti16"), base)))
    loose = dict(base)
    loose["controller.bounds.outputs"] = {"attack": {"min": -0.5, "max": 0.5, "soft": True, "ecr": 100.0}}
    soft = metrics(closed_loop(apply_overrides(load_problem("afti16"), loose)))
    assert soft["violation.outputs.attack"] > hard_ish["violation.outputs.attack"]


def test_table_reference_and_sine():
    p = apply_overrides(
        load_problem("tracking_example"),
        {"simulation.references.y": {"type": "table", "t": [0, 5, 10], "values": [0, 1, 1], "interpolation": "linear"}},
    )
    traj = closed_loop(p)
    np.testing.assert_allclose(traj.ref[:11, 0], np.clip(traj.t[:11] / 5, 0, 1))
    q = closed_loop("dc_servo:sine")
    np.testing.assert_allclose(q.ref[:, 0], np.pi * np.sin(0.4 * q.t))


def test_mimo_transfer_function_model():
    doc = {
        "kind": "linear",
        "name": "mimo_tf",
        "model": {"num": [[[1.0], [0.5]], [[0.0], [2.0]]], "den": [[[1.0, 1.0], [1.0, 2.0]], [[1.0], [1.0, 3.0]]]},
        "controller": {"ts": 0.1, "horizon": 15, "weights": {"outputs": [1, 1], "input_rates": [0.05, 0.05]}},
        "simulation": {"duration": 6.0, "references": {"y1": 1.0, "y2": -0.5}},
    }
    p = load_problem(doc)
    from solvers.linear import build_model

    m = build_model(p)
    assert m.nx == 3 and m.input_names == ["u1", "u2"]  # the zero element adds no state
    # ZOH keeps the DC gain: element by element num(0)/den(0)
    np.testing.assert_allclose(
        control.dcgain(control.ss(m.A, m.B, m.C, m.D, 0.1)), [[1.0, 0.25], [0.0, 2.0 / 3.0]], rtol=1e-8, atol=1e-12
    )
    traj = closed_loop(p)
    np.testing.assert_allclose(traj.y[-1], [1.0, -0.5], atol=2e-3)


def test_output_integrators_follow_the_toolbox_rule():
    """setoutdist 'integrators': by decreasing weight, none on zero-weight outputs, none that
    would make the augmented model undetectable."""
    doc = {
        "kind": "linear",
        "name": "two_lags",
        "model": {"A": [[-1.0, 0.0], [0.0, -2.0]], "B": [[1.0], [1.0]], "C": [[1.0, 0.0], [0.0, 1.0]]},
        "controller": {"ts": 0.1, "estimator": {"type": "kalman"}, "weights": {"outputs": [1.0, 2.0]}},
    }
    assert list(design(load_problem(doc)).estimator.integrators) == [0, 1]
    doc["controller"]["weights"]["outputs"] = [1.0, 0.0]
    assert list(design(load_problem(doc)).estimator.integrators) == [0]
    # an integrating state seen by both outputs: three modes at z = 1 and two outputs, so only
    # one integrator fits, and it goes to the heavier output
    doc["model"] = {"A": [[0.0]], "B": [[1.0]], "C": [[1.0], [2.0]]}
    doc["controller"]["weights"]["outputs"] = [1.0, 3.0]
    assert list(design(load_problem(doc)).estimator.integrators) == [1]
    doc["controller"]["weights"]["outputs"] = [3.0, 1.0]
    assert list(design(load_problem(doc)).estimator.integrators) == [0]


@pytest.mark.parametrize("ref", ["dc_servo", "tracking_example:rate_bounds", "afti16"])
def test_condensed_and_sparse_qps_give_the_same_loop(ref):
    """solver_options.qp_form: both forms describe one QP; the condensed controller's
    predicted states are its model driven by its plan, and the loops agree to the solvers'
    tolerance (1e-5 of each input's scale)."""
    base = load_problem(ref)
    runs = {}
    for form in ("sparse", "condensed"):
        p = apply_overrides(base, {"controller.solver_options.qp_form": form})
        ctrl = design(p)
        assert ctrl.qp.layout.form == form and (ctrl.qp.layout.x is None) == (form == "condensed")
        samples = list(iter_closed_loop(p, controller=ctrl))
        assert all(s.status == "solved" for s in samples), [s.status for s in samples if s.status != "solved"]
        runs[form] = np.array([s.u for s in samples])
        if form == "condensed":
            m = ctrl.model
            assert ctrl.qp.n_eq == 0 and ("slack", "eps", 0) not in ctrl.qp.row_info
            for s in samples[:: max(1, len(samples) // 10)]:
                x = np.asarray(s.predicted_x)[0]
                for j, u in enumerate(np.asarray(s.predicted_u)):
                    v = np.zeros(len(m.md))
                    x = m.A @ x + m.B[:, m.mv] @ (u - (m.nominal.u[m.mv] if m.nominal is not None else 0)) + m.B[:, m.md] @ v
                    if m.nominal is None:
                        np.testing.assert_allclose(x, np.asarray(s.predicted_x)[j + 1], rtol=1e-9, atol=1e-9)
    scale = np.array([max(1.0, float(np.max(np.abs(runs["sparse"][:, i])))) for i in range(runs["sparse"].shape[1])])
    assert np.max(np.abs(runs["sparse"] - runs["condensed"]) / scale) < 1e-5


def test_qp_form_is_set_up_only():
    a = design(load_problem("dc_servo"))
    with pytest.raises(RuntimeUpdateError) as err:
        a.update({"controller.solver_options.qp_form": "sparse"})
    assert err.value.issues[0][0] == "controller.solver_options.qp_form"
    with pytest.raises(ProblemError) as err:
        apply_overrides(load_problem("dc_servo"), {"controller.solver_options.qp_form": "dense"})
    assert err.value.issues[0][0] == "controller.solver_options.qp_form"
