"""3-D scenes: bodies posed by expressions of the state, evaluated per sample."""

from __future__ import annotations

import numpy as np
import pytest

from solvers import ProblemError, apply_overrides, closed_loop, load_problem


def test_cartpole_poses_follow_the_states():
    pb = apply_overrides(load_problem("cartpole"), {"simulation.duration": 0.4})
    tr = closed_loop(pb)
    assert tr.poses is not None and len(tr.poses) == len(tr.t)
    l = 0.5
    for pose, x in zip(tr.poses, tr.x, strict=True):
        p, theta = x[0], x[1]
        assert pose["cart"]["position"] == pytest.approx([p, 0.0, 0.0], abs=1e-12)
        assert pose["tip"]["position"] == pytest.approx([p + l * np.sin(theta), 0.0, l * np.cos(theta)], abs=1e-12)
        assert pose["pole"]["points"][1] == pytest.approx(pose["tip"]["position"], abs=1e-12)
    d = tr.to_dict()
    assert d["poses"][0]["rail"]["position"] == [0.0, 0.0, -0.06]


def test_ocp_samples_and_a_nonsmooth_problem_get_poses_too():
    scene = {"bodies": [{"name": "block", "shape": "box", "position": ["p", "0", "0.05"]}]}
    tr = closed_loop(apply_overrides(load_problem("friction_block"), {"scene": scene, "simulation.duration": 0.3}))
    np.testing.assert_allclose([pose["block"]["position"][0] for pose in tr.poses], tr.x[:, 0], atol=1e-12)
    ocp = closed_loop(
        apply_overrides(
            load_problem("sliding_mode_ocp:fesd4"),
            {"scene": {"bodies": [{"name": "q", "shape": "sphere", "size": [0.05], "position": ["q1", "q2", "0"]}]}},
        )
    )
    np.testing.assert_allclose([pose["q"]["position"][:2] for pose in ocp.poses], ocp.x[:, :2], atol=1e-12)


@pytest.mark.parametrize(
    "bodies, where, needle",
    [
        ([{"name": "a", "shape": "box", "position": ["p", "nope", "0"]}], "scene.bodies.0.position.1", "unknown name"),
        ([{"name": "a", "shape": "box", "rotation": ["0", "0", "theta +"]}], "scene.bodies.0.rotation.2", ""),
        ([{"name": "a", "shape": "box"}, {"name": "a", "shape": "sphere"}], "scene.bodies.1.name", "unique"),
        ([{"name": "a", "shape": "line", "points": [["p", "0", "0"]]}], "scene.bodies.0", "two points"),
        ([{"name": "a", "shape": "box", "color": "red"}], "scene.bodies.0.color", ""),
        ([{"name": "a", "shape": "box", "position": ["__import__('os')", "0", "0"]}], "scene.bodies.0.position.0", ""),
    ],
)
def test_bad_scenes_name_the_field(bodies, where, needle):
    with pytest.raises(ProblemError) as err:
        apply_overrides(load_problem("cartpole"), {"scene": {"bodies": bodies}})
    assert any(p == where and needle in m for p, m in err.value.issues), err.value.issues


def test_a_linear_problem_scene_uses_the_model_state_names():
    pb = load_problem("double_integrator")
    names = [s.name for s in pb.model.states] if pb.model.states else ["x1", "x2"]
    scene = {"bodies": [{"name": "mass", "shape": "box", "position": [names[0], "0", "0"]}]}
    tr = closed_loop(apply_overrides(pb, {"scene": scene, "simulation.duration": 1.0}))
    np.testing.assert_allclose([p["mass"]["position"][0] for p in tr.poses], tr.x[:, 0], atol=1e-12)


def test_samples_carry_the_predicted_paths_of_a_nonlinear_problem() -> None:
    """A nonlinear problem's samples carry the bodies' paths along the prediction (the 3-D
    view draws them); the first point of each path is the body at the predicted x_0, and the
    cart's path is the predicted cart position. Linear problems carry none (cost)."""
    from solvers import iter_closed_loop, load_problem
    from solvers.scene import make_poser

    problem = load_problem("cartpole")
    poser = make_poser(problem)
    loop = iter_closed_loop(problem)
    samples = [next(loop) for _ in range(4)]
    s = samples[3].to_dict()
    paths = s["predicted_poses"]
    assert set(paths) == {"rail", "cart", "pole", "tip"}
    X = s["predicted_x"]
    assert len(paths["tip"]) == len(X)
    p_col = loop.names["states"].index("p")
    assert [pt[0] for pt in paths["cart"]] == pytest.approx([x[p_col] for x in X], abs=1e-12)
    first = poser.poses(s["t"], X[0], s["predicted_u"][0])
    assert paths["tip"][0] == pytest.approx(first["tip"]["position"], abs=1e-12)
    assert paths["pole"][-1] == pytest.approx(poser.poses(s["t"] + (len(X) - 1) * loop.ts, X[-1], s["predicted_u"][-1])["pole"]["points"][-1], abs=1e-12)
    assert "predicted_poses" not in next(iter_closed_loop(load_problem("dc_servo"))).to_dict()


def test_scene_checks_are_remembered_only_for_the_same_scene_model_and_plant():
    """Validation remembers a scene's check by scene, model and plant (batch members differ in
    weights): a weight change reuses it, renamed states are checked again and refused."""
    from solvers import scene as scene_mod

    pb = load_problem("double_integrator")
    names = [s.name for s in pb.model.states] if pb.model.states else ["x1", "x2"]
    scene = {"bodies": [{"name": "mass", "shape": "box", "position": [names[0], "0", "0"]}]}
    pb = apply_overrides(pb, {"scene": scene})  # checked (or remembered)
    before = len(scene_mod._CHECKED)
    apply_overrides(pb, {"controller.horizon": pb.controller.horizon + 1})  # same scene and model
    assert len(scene_mod._CHECKED) == before
    renamed = [{"name": f"{n}_renamed"} for n in names]
    with pytest.raises(ProblemError) as err:
        apply_overrides(pb, {"model.states": renamed})
    assert any(p == "scene.bodies.0.position.0" for p, _ in err.value.issues), err.value.issues
    for _ in range(2):  # a bad scene is refused every time, from memory too
        with pytest.raises(ProblemError) as err2:
            apply_overrides(pb, {"scene": {"bodies": [{"name": "a", "shape": "box", "position": ["nope", "0", "0"]}]}})
        assert any(p == "scene.bodies.0.position.0" for p, _ in err2.value.issues)
