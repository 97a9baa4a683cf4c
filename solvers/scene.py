"""3-D scenes: bodies whose poses are expressions of the state, evaluated per sample.

A problem's optional ``scene`` (:class:`~solvers.spec.Scene`) lists bodies — box, sphere,
cylinder, arrow, line — with a size and a colour, and a ``position`` (x, y, z) and
``rotation`` (roll, pitch, yaw in rad, applied as R = Rz(yaw) Ry(pitch) Rx(roll)) given as
expressions of the plant's states, the inputs, the model parameters (nominal values) and
``t``; a line has ``points`` instead. The expressions are parsed by :mod:`solvers.expr`
(never eval'd) and built once into one CasADi function, so a pose costs microseconds per
sample. :class:`ScenePoser` gives the ``Sample.poses`` dict:
``{body name: {"position": [x, y, z], "rotation": [roll, pitch, yaw]}}`` (lines:
``{"points": [[x, y, z], ...]}``).
"""

from __future__ import annotations

import json
from typing import Any

import casadi as ca
import numpy as np

from . import expr
from .errors import ProblemError
from .memo import IssueMemo


def scene_symbols(problem: Any) -> tuple[list[str], list[str], dict[str, float]]:
    """State names, input names and parameter values a scene of this problem may use."""
    kind = getattr(problem, "kind", "linear")
    plant: Any = getattr(problem.simulation, "plant", None)
    if kind == "linear" and getattr(plant, "type", "model") in ("nonlinear", "nonsmooth"):
        # posed on the plant's states: a linear controller of a nonlinear or hybrid plant
        spec = plant.model
    elif kind == "linear":
        from .linear.model import build_model

        m = build_model(problem)
        return list(m.state_names), list(m.input_names), {}
    else:
        spec = problem.model
    states = [s.name for s in spec.states]
    if getattr(spec, "hysteresis", None) is not None:
        states.append("mode")
    return states, [s.name for s in spec.inputs], {p.name: p.value for p in spec.parameters}


class ScenePoser:
    """``poses(t, x, u)`` for a scene; ProblemError naming ``scene.bodies.<i>...`` on bad input."""

    def __init__(self, scene: Any, states: list[str], inputs: list[str], params: dict[str, float]) -> None:
        self.scene = scene
        names = [*states, *inputs, *params, "t"]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ProblemError(f"the scene cannot tell apart the names {', '.join(dup)}", "scene")
        x, u, t = ca.SX.sym("x", len(states)), ca.SX.sym("u", len(inputs)), ca.SX.sym("t")
        env: dict[str, Any] = {n: x[i] for i, n in enumerate(states)}
        env.update({n: u[i] for i, n in enumerate(inputs)})
        env.update({n: float(v) for n, v in params.items()})
        env["t"] = t
        issues: list[tuple[str, str]] = []
        outs: list[Any] = []
        self.layout: list[tuple[str, str, int]] = []  # (body, key, count)
        seen: set[str] = set()
        for i, body in enumerate(scene.bodies):
            where = f"scene.bodies.{i}"
            if body.name in seen:
                issues.append((f"{where}.name", f"body names must be unique, {body.name!r} repeats"))
            seen.add(body.name)
            groups = (
                [("points", [p for pt in body.points for p in pt])]
                if body.shape == "line"
                else [("position", list(body.position)), ("rotation", list(body.rotation))]
            )
            for key, texts in groups:
                for j, text in enumerate(texts):
                    field = f"{where}.{key}.{j}" if key != "points" else f"{where}.points.{j // 3}.{j % 3}"
                    try:
                        node = expr.parse(str(text), names, field)
                        outs.append(ca.SX(expr.to_casadi(node, env)))
                    except ProblemError as err:
                        issues += err.issues
                self.layout.append((body.name, key, len(texts)))
        if issues:
            raise ProblemError(issues)
        self.nx, self.nu = len(states), len(inputs)
        self.fn = ca.Function("poses", [x, u, t], [ca.vertcat(*outs) if outs else ca.SX(0, 1)])

    def poses(self, t: float, x: Any, u: Any) -> dict[str, Any]:
        xv = np.zeros(self.nx)
        xa = np.asarray(x, float).ravel()[: self.nx]
        xv[: xa.size] = xa
        uv = np.zeros(self.nu)
        if u is not None:
            ua = np.asarray(u, float).ravel()[: self.nu]
            uv[: ua.size] = ua
        vals = np.asarray(self.fn(xv, uv, t), float).ravel()
        out: dict[str, Any] = {}
        i = 0
        for name, key, n in self.layout:
            chunk = [float(v) for v in vals[i : i + n]]
            i += n
            if key == "points":
                out[name] = {"points": [chunk[j : j + 3] for j in range(0, n, 3)]}
            else:
                out.setdefault(name, {})[key] = chunk
        return out


def make_poser(problem: Any, states: list[str] | None = None) -> ScenePoser | None:
    """The poser of a problem's scene (None without one); ``states`` overrides the plant's
    state names (a plant other than the model)."""
    if getattr(problem, "scene", None) is None:
        return None
    st, inputs, params = scene_symbols(problem)
    return ScenePoser(problem.scene, states if states is not None else st, inputs, params)


#: check_scene's answers by what they depend on (the scene, the model, the plant): a batch's
#: members mostly differ in weights, and compiling the same scene again took 40 % of the
#: validation of a dc_servo member
_CHECKED = IssueMemo(64)


def check_scene(problem: Any) -> list[tuple[str, str]]:
    """The scene's issues (parse errors, unknown names), for validation."""
    sim = getattr(problem, "simulation", None)
    parts = {
        "kind": getattr(problem, "kind", "linear"),
        "model": problem.model.model_dump(mode="json"),
        "plant": getattr(getattr(sim, "plant", None), "model_dump", lambda **_: None)(mode="json"),
        "scene": problem.scene.model_dump(mode="json") if problem.scene is not None else None,
    }

    def compute() -> list[tuple[str, str]]:
        try:
            make_poser(problem)
        except ProblemError as err:
            return list(err.issues)
        return []

    return _CHECKED.get(json.dumps(parts, sort_keys=True, default=str), compute)
