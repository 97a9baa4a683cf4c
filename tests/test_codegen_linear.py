"""The linear exporter (solvers.codegen.linear): bundles built with gcc (make) and cmake in
tmp_path replay the recorded Python run to 1e-6; the closed-loop example reproduces it;
hostile names neither break the build nor leave the bundle directory."""

from __future__ import annotations

import io
import re
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import problem_case

from solvers import design, load_problem
from solvers.codegen import export
from solvers.codegen.common import c_comment
from solvers.simulate import closed_loop


def _extract(bundle, root: Path) -> Path:
    with zipfile.ZipFile(io.BytesIO(bundle.to_zip())) as z:
        for name in z.namelist():
            assert not name.startswith("/") and ".." not in name.split("/") and name.split("/")[0] == bundle.folder
        z.extractall(root)
    return root / bundle.folder


def _make_check(folder: Path) -> float:
    out = subprocess.run(["make", "-s", "-j2", "check"], cwd=folder, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    m = re.search(r"max \|u - u_recorded\| = (\S+)", out.stdout)
    assert m, out.stdout
    return float(m.group(1))


# dc_servo's own QP is the condensed one (3 variables); `|sparse` exports its sparse QP (43)
CASES = ["double_integrator", "dc_servo", "dc_servo:sine", "dc_servo|sparse", "mass_spring:preview", "double_integrator|condensed"]


@pytest.mark.parametrize("ref", CASES)
def test_bundle_replays_the_recorded_run(ref: str, tmp_path: Path) -> None:
    problem = problem_case(ref)
    traj = closed_loop(problem)
    bundle = export(problem, traj)
    folder = _extract(bundle, tmp_path)
    worst = _make_check(folder)
    assert worst <= 1e-6
    data = (folder / "src/mpc_data.h").read_text()
    form = problem.controller.solver_options.get("qp_form", "sparse")
    nz = int(re.search(r"#define NZ (\d+)", data).group(1))
    assert nz == design(problem).qp.layout.nz and design(problem).qp.layout.form == form
    assert f"controller's {form} QP" in (folder / "README.md").read_text()
    if ref == "dc_servo":  # the condensed delta-u QP: 2 moves and the slack; plan = u_prev + increments
        assert nz == 3 and "#define CUMSUM_MOVES 1" in data
    if ref == "dc_servo|sparse":
        assert nz == 43 and "#define CUMSUM_MOVES 0" in data
    if ref.startswith("dc_servo"):
        assert "#define KALMAN 1" in data  # Kalman filter (the servo gets no output integrator)
    if ref == "mass_spring:preview":  # previewed references and measured disturbances
        assert (
            bundle.kind.dims["nref"] == problem.controller.horizon
            and bundle.kind.dims["nmd"] == problem.controller.horizon
        )
    # the recorded inputs are the run's
    rows = np.loadtxt(folder / "test_vectors.csv", delimiter=",", skiprows=1, ndmin=2)
    assert np.allclose(rows[:, -bundle.kind.dims["nu"] :], np.asarray(traj.u), atol=0, rtol=0)


def test_closed_loop_example_reproduces_the_python_run(tmp_path: Path) -> None:
    problem = load_problem("dc_servo")
    traj = closed_loop(problem)
    folder = _extract(export(problem, traj), tmp_path)
    out = subprocess.run(["make", "-s", "-j2", "closed_loop"], cwd=folder, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-4000:]
    run = subprocess.run(
        ["./closed_loop", "test_vectors.csv", "cl.csv"], cwd=folder, capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0, run.stderr
    cl = np.loadtxt(folder / "cl.csv", delimiter=",", skiprows=1, ndmin=2)
    ny = np.asarray(traj.y).shape[1]
    assert np.allclose(cl[:, 0], traj.t)
    assert np.max(np.abs(cl[:, 1 : 1 + ny] - np.asarray(traj.y))) < 1e-6
    assert np.max(np.abs(cl[:, 1 + ny :] - np.asarray(traj.u))) < 1e-6


def test_bundle_builds_with_cmake_and_passes_ctest(tmp_path: Path) -> None:
    folder = _extract(export("double_integrator"), tmp_path)
    for cmd in (["cmake", "-S", ".", "-B", "build"], ["cmake", "--build", "build", "-j2"]):
        out = subprocess.run(cmd, cwd=folder, capture_output=True, text=True, timeout=240)
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    out = subprocess.run(
        ["ctest", "--output-on-failure"], cwd=folder / "build", capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stdout[-3000:]


def test_hostile_names_neither_break_the_build_nor_escape(tmp_path: Path) -> None:
    d = load_problem("double_integrator").model_dump(mode="json", exclude_none=True)
    d["name"] = ".."  # the spec's pattern allows dots: a name of dots must not climb out
    d["title"] = '*/ #include <stdio.h>\n"q"'
    # signal names are identifiers (the spec's pattern), C keywords included
    d.pop("variants", None)
    d["model"]["states"] = [{"name": "int"}, {"name": "while"}]
    d["model"]["inputs"] = [{"name": "return"}]
    d["model"]["outputs"] = [{"name": "double"}]
    d["controller"]["bounds"] = {"inputs": {"return": {"min": -1.0, "max": 1.0}}}
    problem = load_problem(d)
    assert export(problem).folder == "mpc_problem"
    # a name that bypassed validation (model_copy): quotes, newline, ../, comment ends, keywords
    evil = 'evil"; int main(void) { return 1; } */ /*\n../../../tmp/x\\ while'
    bundle = export(problem.model_copy(update={"name": evil}))
    assert re.fullmatch(r"[a-z0-9_]+", bundle.folder) and bundle.folder.startswith("mpc_")
    root = tmp_path / "out"
    folder = _extract(bundle, root)
    assert all(p.resolve().is_relative_to(root.resolve()) for p in root.rglob("*"))
    for path, text in bundle.files.items():
        if path.endswith((".c", ".h")) and isinstance(text, str):
            rest = text.replace(c_comment(evil), "")  # the name only as a comment's text
            assert "main(void) { return 1; }" not in rest and "../../../tmp" not in rest, path
    assert _make_check(folder) <= 1e-6


def test_timing_program_and_readme_step_time(tmp_path: Path) -> None:
    """`make time` builds tests/timing.c and prints mpc_step's median and p95; the README
    states the recorded Python run's step time (from the trajectory) next to it."""
    problem = load_problem("double_integrator")
    traj = closed_loop(problem)
    folder = _extract(export(problem, traj), tmp_path)
    out = subprocess.run(["make", "-s", "timing"], cwd=folder, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-3000:]
    run = subprocess.run(["./timing", "test_vectors.csv", "3"], cwd=folder, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    m = re.match(r"(\d+) steps x 3 passes: mpc_step median ([0-9.]+) us, p95 ([0-9.]+) us, max ([0-9.]+) us", run.stdout)
    assert m, run.stdout
    assert int(m.group(1)) == len(traj.t) - 1 and 0 < float(m.group(2)) <= float(m.group(3)) <= float(m.group(4))
    text = (folder / "README.md").read_text()
    py = 1e6 * float(np.median(np.asarray(traj.solve_time_s)[1:]))
    assert "## Step time" in text and f"took {py:.1f} us per step in the median" in text
