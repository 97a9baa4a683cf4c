"""C code bundles: ``export(problem, trajectory)`` -> a :class:`Bundle` (files + a zip).

One module per kind with its templates beside it (plain Python string templates):
``linear`` (OSQP's generated C for the QP, our glue for the estimator and the QP vectors),
``rti`` (SQP-RTI: CasADi-generated dynamics and a library-free QP solver) and ``cgmres``
(CasADi-generated F(U, x, t) and a generic C/GMRES loop). ``common`` holds what every bundle
shares: include/mpc.h (the fixed API), test_vectors.csv, tests/replay.c, the Makefile,
CMakeLists.txt and the README.

Controllers without an exporter (Ipopt, ParNMPC, the LP-based MPC, nonsmooth problems) are
refused with a ProblemError on ``controller.solver`` naming the ones that can be exported.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ProblemError
from .common import (
    REPLAY_C,
    TIMING_C,
    KindExport,
    api_header,
    cmakelists,
    makefile,
    readme,
    sanitize,
    test_vectors_csv,
    to_zip,
)

#: (kind, solver) -> the exporter module's name
EXPORTERS = {("linear", "osqp"): "linear", ("nonlinear", "sqp_rti"): "rti", ("nonlinear", "cgmres"): "cgmres"}


def exportable() -> list[str]:
    return [f"{k} {s}" for k, s in EXPORTERS]


def check_exportable(problem: Any) -> str:
    """The exporter's module name for a problem, or a ProblemError naming the field."""
    kind = getattr(problem, "kind", "")
    solver = getattr(getattr(problem, "controller", None), "solver", "")
    key = (kind, solver)
    if key not in EXPORTERS:
        what = f"a {kind} problem" + (f" with solver {solver!r}" if solver else "")
        raise ProblemError(
            f"{what} cannot be exported to C yet; exportable: {', '.join(exportable())}",
            "controller.solver" if solver else "kind",
        )
    if getattr(problem.controller, "mode", "mpc") == "ocp":
        raise ProblemError("an open-loop OCP (mode = 'ocp') has no controller to export", "controller.mode")
    return EXPORTERS[key]


@dataclass
class Bundle:
    folder: str
    files: dict[str, str | bytes]
    kind: KindExport

    def to_zip(self) -> bytes:
        return to_zip(self.folder, self.files)


def _trajectory(problem: Any, trajectory: Any) -> Any:
    from ..simulate import Trajectory, closed_loop

    if trajectory is None:
        return closed_loop(problem)
    if isinstance(trajectory, Mapping):
        return Trajectory.from_dict(trajectory)
    return trajectory


def controller_inputs(problem: Any, traj: Any) -> list[dict[str, Any]]:
    """What the recorded run's controller received and applied per step: t, meas, ref (with
    the preview window when the controller previews, flattened row-major), md, u."""
    from ..simulate import ClosedLoop

    loop = ClosedLoop(problem)
    ts = loop.ts
    rows = []
    for k in range(len(traj.t)):
        t = float(traj.t[k])
        if loop.preview_r:
            ref = np.asarray(loop.references(t + ts * np.arange(1, loop.n_preview + 1)), float).ravel()
        else:
            ref = np.asarray(loop.references(t), float).ravel()
        if loop.md.size:
            md = loop.md(t + ts * np.arange(loop.N)) if loop.preview_v else loop.md(t)
            md = np.asarray(md, float).ravel()
        else:
            md = np.zeros(0)
        rows.append({"t": t, "meas": np.asarray(traj.meas[k], float).ravel(), "ref": ref, "md": md, "u": np.asarray(traj.u[k], float).ravel()})
    return rows


def export(problem: Any, trajectory: Any = None) -> Bundle:
    """The C bundle of a problem's controller; the test vectors come from ``trajectory`` (a
    Trajectory or its dict, e.g. a stored run's) or from a fresh closed-loop run."""
    from ..spec import load_problem

    problem = load_problem(problem)
    module = check_exportable(problem)
    traj = _trajectory(problem, trajectory)
    rows = controller_inputs(problem, traj)
    import importlib

    kind: KindExport = importlib.import_module(f"{__name__}.{module}").generate(problem, rows)
    folder = f"mpc_{sanitize(problem.name)}"
    problem_json = json.dumps(problem.model_dump(mode="json", exclude_none=True), indent=2, sort_keys=True)
    files: dict[str, str | bytes] = dict(kind.files)
    files["include/mpc.h"] = api_header(kind.dims, kind.ts, problem.name)
    files["tests/replay.c"] = REPLAY_C
    files["tests/timing.c"] = TIMING_C
    files["test_vectors.csv"] = test_vectors_csv(rows, kind.dims)
    files["Makefile"] = makefile(kind)
    files["CMakeLists.txt"] = cmakelists(kind)
    files["README.md"] = readme(problem.name, folder, kind, problem_json, len(rows), getattr(traj, "solve_time_s", None))
    return Bundle(folder=folder, files=files, kind=kind)


__all__ = ["Bundle", "KindExport", "check_exportable", "controller_inputs", "export", "exportable", "sanitize"]
