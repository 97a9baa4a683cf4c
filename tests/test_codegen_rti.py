"""The SQP-RTI C bundle (solvers.codegen.rti): the quadrotor's bundle (variant ``rti``:
OSQP in Python, whose inputs agree with a tightly solved QP to ~3e-7) builds with gcc and with
CMake, and the C controller replays the recorded run to 1e-5 over the whole run."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from solvers import ProblemError, load_problem
from solvers.codegen import export
from solvers.simulate import closed_loop

pytestmark = pytest.mark.skipif(
    shutil.which("gcc") is None or shutil.which("make") is None, reason="needs gcc and make"
)


def _write(bundle, root: Path) -> Path:
    for rel, data in bundle.files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data.encode() if isinstance(data, str) else data)
    return root


def _max_diff(out: str) -> float:
    m = re.search(r"max \|u - u_recorded\| = ([0-9.eE+-]+)", out)
    assert m, out
    return float(m.group(1))


@pytest.fixture(scope="module")
def quadrotor_bundle(tmp_path_factory: pytest.TempPathFactory):
    problem = load_problem("quadrotor:rti")
    traj = closed_loop(problem)
    bundle = export(problem, traj)
    return bundle, _write(bundle, tmp_path_factory.mktemp("rti") / bundle.folder)


def test_quadrotor_rti_replays_to_1e5_with_make(quadrotor_bundle) -> None:
    bundle, root = quadrotor_bundle
    assert bundle.kind.tolerance == 1e-5
    src = (root / "src/mpc_rti.c").read_text()
    assert "malloc" not in src and src.count("calloc(") == 1
    assert "quadrotor" not in src.lower()  # the problem name only in the folder, comments, README
    build = subprocess.run(["make", "-j2"], cwd=root, capture_output=True, text=True)
    assert build.returncode == 0, build.stderr[-3000:]
    run = subprocess.run(["./replay", "test_vectors.csv"], cwd=root, capture_output=True, text=True)
    diff = _max_diff(run.stdout)
    print("quadrotor rti: C vs recorded", diff)
    assert run.returncode == 0, run.stdout + run.stderr
    assert diff <= 1e-5
    n = len((root / "test_vectors.csv").read_text().strip().splitlines()) - 1
    assert run.stdout.startswith(f"{n} steps")
    # the closed-loop example runs and brings the quadrotor near hover
    ex = subprocess.run(["./closed_loop"], cwd=root, capture_output=True, text=True)
    assert ex.returncode == 0, ex.stderr
    last = [float(v) for v in ex.stdout.strip().splitlines()[-1].split(",")]
    assert abs(last[1]) < 0.1 and abs(last[2]) < 0.1


@pytest.mark.skipif(shutil.which("cmake") is None, reason="needs cmake")
def test_quadrotor_rti_builds_with_cmake(quadrotor_bundle, tmp_path: Path) -> None:
    bundle, root = quadrotor_bundle
    src = tmp_path / "b"
    shutil.copytree(root, src, ignore=shutil.ignore_patterns("*.o", "*.a", "replay", "closed_loop"))
    cfg = subprocess.run(["cmake", "-S", str(src), "-B", str(src / "build")], capture_output=True, text=True)
    assert cfg.returncode == 0, cfg.stderr[-2000:]
    b = subprocess.run(["cmake", "--build", str(src / "build"), "-j2"], capture_output=True, text=True)
    assert b.returncode == 0, b.stdout[-3000:] + b.stderr[-3000:]
    run = subprocess.run([str(src / "build/replay"), str(src / "test_vectors.csv")], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert _max_diff(run.stdout) <= 1e-5


def test_unsupported_rti_configurations_are_refused() -> None:
    from solvers.codegen.rti import generate
    from solvers.spec import apply_overrides

    p = apply_overrides(load_problem("quadrotor:rti"), {"controller.solver_options.hessian": "exact"})
    with pytest.raises(ProblemError, match="Gauss-Newton"):
        generate(p, [])
