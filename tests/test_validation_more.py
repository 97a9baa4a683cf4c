"""More validation: field paths of union members, checks that used to wait for design, and
the QP details that came with them (soft rows, the weighted steady-state target)."""

import math
import tomllib

import numpy as np
import pytest

from problems import library_path
from solvers import ProblemError, apply_overrides, closed_loop, design, load_problem, metrics
from solvers.linear.qp import build_qp, make_design, steady_state_map
from solvers.spec import problem_from_dict

PLANT2 = {"type": "linear", "A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0], [1.0, 0.0]]}


def lib(name: str, variants: bool = False) -> dict:
    doc = tomllib.loads(library_path(name).read_text())
    if not variants:
        doc.pop("variants", None)
    return doc


def changed(name: str, **paths) -> dict:
    """A library document with dotted paths (``__`` for ``.``) set."""
    doc = lib(name)
    for path, value in paths.items():
        parts = path.split("__")
        cur = doc
        for p in parts[:-1]:
            cur = cur[int(p)] if isinstance(cur, list) else cur.setdefault(p, {})
        if isinstance(cur, list):
            cur[int(parts[-1])] = value
        else:
            cur[parts[-1]] = value
    return doc


def issues_of(doc) -> list[tuple[str, str]]:
    with pytest.raises(ProblemError) as err:
        problem_from_dict(doc)
    return err.value.issues


def only_issue(doc) -> tuple[str, str]:
    issues = issues_of(doc)
    assert len(issues) == 1, issues
    return issues[0]


# 1. x0 against the plant's states --------------------------------------------------------


def test_x0_is_checked_against_a_different_plant():
    ok = changed("dc_servo", simulation__plant=PLANT2, simulation__x0=[0.1, 0.0])
    p = problem_from_dict(ok)
    traj = closed_loop(apply_overrides(p, {"simulation.duration": 0.3}))
    assert traj.x[0].tolist() == [0.1, 0.0]
    bad = changed("dc_servo", simulation__plant=PLANT2, simulation__x0=[0.0, 0.0, 0.0, 0.0])
    assert only_issue(bad) == ("simulation.x0", "expected 2 values (one per state of simulation.plant), got 4")


def test_x0_is_checked_against_the_model_states_otherwise():
    bad = changed("dc_servo", simulation__x0=[0.0, 0.0])
    assert only_issue(bad) == ("simulation.x0", "expected 4 values (one per state), got 2")


# 2. plant feedthrough -------------------------------------------------------------------


def test_plant_feedthrough_from_a_manipulated_input_is_refused():
    bad = changed("dc_servo", simulation__plant={**PLANT2, "D": [[0.5], [0.0]]})
    path, msg = only_issue(bad)
    assert path == "simulation.plant.D"
    assert msg == (
        "direct feedthrough from manipulated input 'V' is not supported "
        "(D must be zero in the manipulated-input columns, as in the MPC Toolbox)"
    )
    # zeros are fine
    problem_from_dict(changed("dc_servo", simulation__plant={**PLANT2, "D": [[0.0], [0.0]]}))


# 3. design-time checks at load time -------------------------------------------------------


def test_lqr_terminal_cost_without_input_weights_is_refused_at_load():
    doc = changed("double_integrator", controller__terminal={"cost": "lqr"}, controller__weights__inputs=[0.0])
    assert only_issue(doc) == (
        "controller.terminal.cost",
        "an LQR terminal cost needs positive weights on the inputs (or on the input rates)",
    )


def test_lqr_terminal_cost_without_a_stabilizing_riccati_solution_is_refused_at_load():
    doc = changed(
        "double_integrator",
        model__A=[[2.0, 0.0], [0.0, 0.5]],
        model__C=[[1.0, 1.0]],
        controller__terminal={"cost": "lqr"},
    )
    path, msg = only_issue(doc)
    assert path == "controller.terminal.cost" and "no stabilizing solution" in msg


def test_lp_with_an_lqr_terminal_cost_is_refused_at_load():
    doc = changed("double_integrator", controller__terminal={"cost": "lqr"}, controller__solver="lp")
    path, msg = only_issue(doc)
    assert path == "controller.terminal.cost" and "LQR terminal cost is quadratic" in msg
    # and LinearLP still refuses it when handed an unchecked problem
    from solvers.linear.lp import LinearLP

    with pytest.raises(ProblemError, match="LQR terminal cost is quadratic"):
        LinearLP(problem_from_dict(doc, check=False))


def test_undetectable_kalman_model_is_refused_at_load():
    doc = changed("dc_servo", model__C=[[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    assert only_issue(doc) == (
        "controller.estimator.type",
        "the model is not detectable from its measured outputs, so no Kalman filter exists",
    )


def test_cli_validate_refuses_what_design_refuses():
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    exe = shutil.which("mpc-studio", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "server.cli"]
    sets = ["--set", 'controller.terminal={"cost": "lqr"}', "--set", "controller.weights.inputs=[0]"]
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        [*cmd, "validate", "double_integrator", *sets], capture_output=True, text=True, cwd=root, timeout=120
    )
    assert r.returncode == 2, r.stdout + r.stderr
    assert "error: controller.terminal.cost: an LQR terminal cost needs positive weights" in r.stderr


def test_metrics_of_a_variant_run_ignore_the_other_variants():
    # lp on top of lqr_terminal would be invalid; the run's problem keeps its variants
    traj = closed_loop(load_problem("double_integrator:lqr_terminal"))
    assert "lp" in traj.problem["variants"]
    m = metrics(traj)
    assert m["max_violation"] is not None


def test_design_still_refuses_unchecked_problems():
    doc = changed("double_integrator", controller__terminal={"cost": "lqr"}, controller__weights__inputs=[0.0])
    with pytest.raises(ProblemError, match="positive weights"):
        design(problem_from_dict(doc, check=False))


# 4. variants do not repeat the base problem's issues --------------------------------------


def test_variant_issues_are_not_repeated_from_the_base_problem():
    doc = lib("dc_servo", variants=True)
    doc["controller"]["weights"]["outputs"] = [1.0, 1.0, 1.0]
    doc["variants"]["bad"] = {"controller.horizon": 5, "controller.control_horizon": 7}
    issues = issues_of(doc)
    assert ("controller.weights.outputs", "expected 2 values (one per output), got 3") in issues
    assert not any(p.endswith(".controller.weights.outputs") for p, _ in issues), issues
    assert ("variants.bad.controller.control_horizon", "must be <= horizon (5), got 7") in issues
    assert len(issues) == 2, issues


# 5. union tags are not part of field paths -------------------------------------------------


@pytest.mark.parametrize(
    "paths, where, message",
    [
        (
            {"simulation__references__thetaL_out": {"type": "step", "amp": 1}},
            "simulation.references.thetaL_out.amp",
            "unknown field 'amp' in simulation.references.thetaL_out",
        ),
        (
            {"simulation__references__thetaL_out": {"type": "table", "t": [0, 1], "values": [1]}},
            "simulation.references.thetaL_out",
            "t has 2 entries but values has 1",
        ),
        (
            {"simulation__references__thetaL_out": {"type": "table", "t": [1, 0], "values": [1, 2]}},
            "simulation.references.thetaL_out",
            "t must be non-decreasing",
        ),
        (
            {"controller__weights__outputs": "high"},
            "controller.weights.outputs",
            "expected a number or a list of numbers, got the string 'high'",
        ),
        (
            {"controller__weights__outputs": [1.0, "a"]},
            "controller.weights.outputs.1",
            "Input should be a valid number, unable to parse string as a number",
        ),
        (
            {"controller__control_horizon": "two"},
            "controller.control_horizon",
            "expected an integer or a list of integers, got the string 'two'",
        ),
        (
            {"controller__estimator__process_noise": {"a": 1}},
            "controller.estimator.process_noise",
            "expected a number or a list of numbers, got a table",
        ),
    ],
)
def test_union_member_tags_are_left_out_of_paths(paths, where, message):
    assert only_issue(changed("dc_servo", **paths)) == (where, message)


def test_linear_plant_fields_have_plain_paths():
    doc = changed("dc_servo", simulation__plant={"type": "linear", "B": [[0], [1]], "C": [[1, 0], [1, 0]]})
    assert issues_of(doc) == [("simulation.plant.A", "Field required")]
    doc = changed("dc_servo", simulation__plant={**PLANT2, "A": [[0.0, math.nan], [0.0, 0.0]]})
    assert issues_of(doc) == [("simulation.plant.A.0.1", "must be a finite number (NaN and inf are not allowed)")]
    doc = changed("dc_servo", simulation__plant={**PLANT2, "colour": "red"})
    assert issues_of(doc) == [("simulation.plant.colour", "unknown field 'colour' in simulation.plant")]


def test_transfer_function_nesting_errors_name_the_coefficient():
    doc = changed("tracking_example", model__num=[[[1.0, "x"]]], model__den=[[[1.0, 0.4, 1.0]]])
    assert issues_of(doc) == [("model.num.0.0.1", "Input should be a valid number, unable to parse string as a number")]
    doc = changed("tracking_example", model__num="one")
    path, msg = only_issue(doc)
    assert path == "model.num" and msg.startswith("expected a list of numbers or a list of lists")


def test_no_path_part_looks_like_a_type_tag():
    bad = [
        {"controller__weights__inputs": "x"},
        {"simulation__references__thetaL_out": {"type": "sine", "omega": "fast"}},
        {"simulation__references__thetaL_out": {"type": "constant", "value": math.inf}},
        {"simulation__plant": {"type": "model", "A": [[1.0]]}},
        {"simulation__plant": {**PLANT2, "ts": -1.0}},
    ]
    for paths in bad:
        for path, _ in issues_of(changed("dc_servo", **paths)):
            parts = path.split(".")
            assert not any(
                "[" in p or p in ("float", "int", "constant", "step", "sine", "table", "linear", "model")
                for p in parts[1:]
            ), path


# 6. mixed constraints ---------------------------------------------------------------------


def test_mixed_constraint_steps_order_is_checked():
    doc = changed("dc_servo", controller__mixed_constraints=[{"inputs": {"V": 1.0}, "max": 1.0, "steps": [3, 1]}])
    assert only_issue(doc) == (
        "controller.mixed_constraints.0",
        "steps must be [first, last] with 0 <= first <= last, got [3, 1]",
    )


def test_mixed_constraint_bounds_may_be_infinite_but_not_nan():
    doc = changed("dc_servo", controller__mixed_constraints=[{"inputs": {"V": 1.0}, "min": -math.inf, "max": 100.0}])
    p = problem_from_dict(doc)
    assert p.controller.mixed_constraints[0].min == -math.inf
    qp = build_qp(make_design(p), "sparse")
    rows = [qp.n_eq + i for i, r in enumerate(qp.row_info) if r[0] == "mixed"]
    assert len(rows) == 10 and np.all(qp.hi[rows] == 100.0) and np.all(qp.lo[rows] <= -1e30)
    traj = closed_loop(apply_overrides(p, {"simulation.duration": 2.0}))
    assert all(s == "solved" for s in traj.status)
    # u(1..N-1) of every plan respect it (the constraint holds at prediction steps 1..N)
    assert np.max(traj.predicted_u[:, 1:]) <= 100.0 + 1e-6
    doc = changed("dc_servo", controller__mixed_constraints=[{"inputs": {"V": 1.0}, "max": math.nan}])
    assert only_issue(doc) == ("controller.mixed_constraints.0.max", "NaN is not a bound")


# 7. messages --------------------------------------------------------------------------------


@pytest.mark.parametrize("key", ["process_noise", "measurement_noise", "integrator_noise"])
def test_negative_kalman_noise_is_not_called_a_weight(key):
    doc = changed("dc_servo", **{f"controller__estimator__{key}": [-1.0]})
    assert only_issue(doc) == (f"controller.estimator.{key}", "must be >= 0")


def test_counts_of_one_are_singular():
    doc = changed("dc_servo", controller__estimator__measurement_noise=[1.0, 2.0])
    assert only_issue(doc) == (
        "controller.estimator.measurement_noise",
        "expected 1 value (one per measured output), got 2",
    )
    doc = changed("dc_servo", controller__input_targets=[1.0, 2.0])
    assert only_issue(doc) == ("controller.input_targets", "expected 1 value (one per manipulated input), got 2")
    doc = changed("dc_servo", simulation__plant={**PLANT2, "B": [[0.0, 0.0], [1.0, 0.0]]})
    assert only_issue(doc) == ("simulation.plant.B", "expected 1 column (one per model input), got 2")
    doc = changed("dc_servo", controller__weights__outputs=[1.0, 1.0, 1.0])
    assert only_issue(doc) == ("controller.weights.outputs", "expected 2 values (one per output), got 3")


# 8. model.ts of a continuous model ---------------------------------------------------------


def test_ts_of_a_continuous_model_is_refused():
    assert only_issue(changed("dc_servo", model__ts=0.1)) == ("model.ts", "only used with time = 'discrete'")
    problem_from_dict(changed("double_integrator", model__ts=1.0))  # discrete: fine


@pytest.mark.parametrize("name", ["afti16", "dc_servo", "double_integrator", "mass_spring", "tracking_example"])
def test_library_files_still_validate(name):
    assert load_problem(name).name == name


# 9. biproper transfer functions ------------------------------------------------------------


def test_biproper_transfer_function_is_reported_at_num():
    doc = changed("tracking_example", model__num=[1.0, 0.0, 1.0])
    path, msg = only_issue(doc)
    assert path == "model.num"
    assert "transfer function from manipulated input 'u' to output 'y' has direct feedthrough" in msg
    # state space models keep the model.D message
    doc = changed("dc_servo", model__D=[[0.5], [0.0]])
    assert only_issue(doc)[0] == "model.D"


# 10. no follow-on errors -----------------------------------------------------------------------


def test_duplicate_signal_names_do_not_cause_follow_on_errors():
    doc = changed("dc_servo", model__outputs__1__name="thetaL")
    assert only_issue(doc) == ("model", "signal names must be unique, repeated: thetaL")


def test_no_manipulated_input_does_not_cause_follow_on_errors():
    doc = changed("mass_spring", model__inputs__0__kind="measured_disturbance")
    assert only_issue(doc) == ("model.inputs", "at least one input must be manipulated")


# 11. noise under full-state feedback -------------------------------------------------------------


def test_noise_under_full_state_feedback_is_refused():
    doc = changed("double_integrator", simulation__noise={"std": {"y": 0.1}})
    path, msg = only_issue(doc)
    assert path == "simulation.noise"
    assert "full_state" in msg and "kalman" in msg
    doc["controller"]["estimator"] = {"type": "kalman"}
    problem_from_dict(doc)


# 12. the steady-state target is weighted ---------------------------------------------------------

TWO_LAGS = {
    "kind": "linear",
    "name": "two_lags",
    "source": "tests",
    "model": {
        "A": [[-1.0, 0.0], [0.0, -2.0]],
        "B": [[1.0], [1.0]],
        "C": [[1.0, 0.0], [0.0, 1.0]],
        "inputs": [{"name": "u"}],
        "outputs": [{"name": "y1"}, {"name": "y2", "scale": 2.0}],
    },
    "controller": {
        "ts": 0.2,
        "horizon": 2,
        "weights": {"outputs": [1.0, 0.0], "input_rates": [0.1]},
        "terminal": {"cost": "lqr"},
    },
    "simulation": {"duration": 10.0, "references": {"y1": 1.0, "y2": 7.0}},
}


def _target(p, r):
    d = make_design(p)
    th = np.zeros(d.ntheta)
    th[d.theta_slices()["r"]] = np.tile(r, d.N)
    return steady_state_map(d) @ th


def test_unweighted_output_does_not_move_the_steady_state_target():
    p = load_problem(TWO_LAGS)
    a, b = _target(p, [1.0, 7.0]), _target(p, [1.0, -3.0])
    np.testing.assert_allclose(a, b, atol=1e-12)
    # a steady state (exactly) with y1 on its reference: xs = (1, 0.5), us = 1
    np.testing.assert_allclose(a, [1.0, 0.5, 1.0], atol=1e-12)
    # so the closed loop with an LQR terminal cost tracks y1 without offset (the
    # unweighted least-squares target gave y1 = 1.034 here)
    traj = closed_loop(p)
    assert abs(traj.y[-1, 0] - 1.0) < 1e-6


def test_weighted_target_is_the_weighted_least_squares_steady_state():
    # both outputs weighted: the target minimizes (w1 (y1 - r1))^2 + (w2/s2 (y2 - r2))^2 over
    # steady states y = (us, us / 2)
    p = apply_overrides(load_problem(TWO_LAGS), {"controller.weights.outputs": [1.0, 3.0]})
    w1, w2 = 1.0, 3.0 / 2.0
    r1, r2 = 1.0, 7.0
    us = (w1**2 * r1 + w2**2 * r2 * 0.5) / (w1**2 + w2**2 * 0.25)
    np.testing.assert_allclose(_target(p, [r1, r2]), [us, us / 2, us], rtol=1e-12)


def test_regulation_target_is_zero():
    p = load_problem("double_integrator:lqr_terminal")
    d = make_design(p)
    th = np.zeros(d.ntheta)
    th[d.theta_slices()["x"]] = [3.0, -1.0]
    np.testing.assert_allclose(steady_state_map(d) @ th, 0.0, atol=1e-14)


# 13. LP terminal weight --------------------------------------------------------------------------


def test_lp_terminal_matrix_need_not_be_symmetric():
    doc = changed(
        "double_integrator",
        controller__solver="lp",
        controller__terminal={"cost": "matrix", "P": [[1.0, 2.0], [0.0, 1.0]]},
    )
    p = problem_from_dict(doc)
    traj = closed_loop(p)
    assert np.all(np.isfinite(traj.u))
    doc["controller"]["terminal"]["P"] = [[1.0]]
    assert only_issue(doc) == ("controller.terminal.P", "expected a 2 x 2 matrix (one row per state)")
    doc = changed("double_integrator", controller__terminal={"cost": "matrix", "P": [[1.0, 2.0], [0.0, 1.0]]})
    assert only_issue(doc) == ("controller.terminal.P", "must be symmetric positive semidefinite")


# 14. load_problem of something that is no problem ---------------------------------------------------


@pytest.mark.parametrize("source", [[1, 2], 3, None, (1,)])
def test_load_problem_of_a_non_problem(source):
    with pytest.raises(ProblemError) as err:
        load_problem(source)
    assert err.value.issues == [("", "a problem must be a table/object, a file path or a library name")]


# 15. soft bounds: rows only for finite sides -------------------------------------------------------


def test_soft_bound_rows_only_for_finite_sides():
    p = apply_overrides(
        load_problem("dc_servo"), {"controller.bounds.outputs.T": {"max": 78.5398, "soft": True, "steps": [1, 3]}}
    )
    qp = build_qp(make_design(p), "sparse")
    t_rows = [r for r in qp.row_info if r[1] == "T"]
    assert [r[0] for r in t_rows] == ["outputs:hi"] * 3
    both = build_qp(make_design(load_problem("dc_servo")), "sparse")
    assert [r[0] for r in both.row_info if r[1] == "T"] == ["outputs:lo"] * 3 + ["outputs:hi"] * 3
    none = apply_overrides(load_problem("dc_servo"), {"controller.bounds.outputs.T": {"min": -math.inf, "soft": True}})
    assert not [r for r in build_qp(make_design(none), "sparse").row_info if r[1] == "T"]


def test_soft_bound_side_change_at_run_time_rebuilds():
    p = apply_overrides(
        load_problem("dc_servo"), {"controller.bounds.outputs.T": {"max": 78.5398, "soft": True, "steps": [1, 3]}}
    )
    ctrl = design(p)
    ctrl.step(0.0, np.zeros(1), np.array([np.pi, 0.0]))
    out = ctrl.update({"controller.bounds.outputs.T": {"min": -78.5398, "max": 78.5398, "soft": True, "steps": [1, 3]}})
    assert out["rebuilt"] is True
    r = ctrl.step(0.1, np.zeros(1), np.array([np.pi, 0.0]))
    assert r.status == "solved" and r.info["rebuilt"] == 1.0


# 16. results ---------------------------------------------------------------------------------------


def test_trajectory_units_have_the_measurements():
    traj = closed_loop(apply_overrides(load_problem("dc_servo"), {"simulation.duration": 0.3}))
    assert traj.names["measurements"] == ["thetaL_out"] and traj.units["measurements"] == ["rad"]
    traj = closed_loop(apply_overrides(load_problem("double_integrator"), {"simulation.duration": 2.0}))
    assert len(traj.units["measurements"]) == len(traj.names["measurements"]) == 2


def test_weights_that_would_overflow_the_qp_are_refused():
    from solvers import ProblemError, apply_overrides, load_problem

    with pytest.raises(ProblemError) as err:
        apply_overrides(load_problem("dc_servo"), {"controller.weights.outputs": [1e308, 0.0]})
    assert err.value.issues[0][0] == "controller.weights.outputs"
    assert "overflow" in err.value.issues[0][1]


def test_kalman_checks_are_remembered_by_all_that_the_filter_reads():
    """Validation remembers the Kalman filter's check (detectability, its Riccati equation) by
    the model's matrices, the estimator settings and the output weights: a batch member that
    changes an input-rate weight reuses it, a new noise setting is checked again, and an
    undetectable model is refused every time, also when the answer comes from memory."""
    from solvers.linear import model as model_mod

    pb = load_problem("dc_servo")
    rates = list(pb.controller.weights.input_rates or [0.1])
    apply_overrides(pb, {"controller.weights.input_rates": [rates[0] + 0.5]})
    before = len(model_mod._KALMAN_CHECKED)
    apply_overrides(pb, {"controller.weights.input_rates": [rates[0] + 0.25]})
    assert len(model_mod._KALMAN_CHECKED) == before  # the same filter: remembered
    apply_overrides(pb, {"controller.estimator.measurement_noise": 0.37})
    assert len(model_mod._KALMAN_CHECKED) == before + 1  # another filter: checked
    di = load_problem("double_integrator")
    for _ in range(2):
        with pytest.raises(ProblemError) as err:
            apply_overrides(di, {"model.C": [[0.0, 1.0]], "controller.estimator.type": "kalman"})  # x1 unseen
        assert any(p == "controller.estimator.type" and "detectable" in m for p, m in err.value.issues), err.value.issues
