"""The C/GMRES bundle (issue 8): semi_active_damper exported, built with gcc (make) and with
cmake in tmp_path, the recorded run replayed through the C controller, and the closed-loop
example run."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from solvers import load_problem
from solvers.codegen import export

MAX_RE = re.compile(r"(\d+) steps, max \|u - u_recorded\| = ([0-9.eE+-]+)")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    b = export(load_problem("semi_active_damper"))
    root = tmp_path_factory.mktemp("cgmres") / b.folder
    for path, data in b.files.items():
        p = root / path
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
    r = subprocess.run(["make", "-s", "-j2", "CC=gcc"], cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return root, b


def _replay(root: Path, csv: str) -> tuple[int, int, float]:
    r = subprocess.run(["./replay", csv], cwd=root, capture_output=True, text=True, timeout=120)
    m = MAX_RE.search(r.stdout)
    assert m, r.stdout + r.stderr
    return r.returncode, int(m.group(1)), float(m.group(2))


def test_bundle_layout_and_no_names_in_c(bundle: tuple[Path, object]) -> None:
    root, b = bundle
    files = b.files  # type: ignore[attr-defined]
    for f in ("src/cgmres_gen.c", "src/cgmres_gen.h", "src/mpc_cgmres.c", "examples/closed_loop.c", "include/mpc.h"):
        assert f in files
    glue = files["src/mpc_cgmres.c"]
    assert "malloc" not in glue.replace("no malloc", "") and glue.count("calloc(") == 1
    # the problem's signal names reach C only in comments (none here besides the problem name)
    gen = files["src/cgmres_gen.c"]
    for name in ("x1", "x2", "semi_active"):
        assert not re.search(rf"\b{name}\b", gen)


def test_replay_of_the_recorded_run(bundle: tuple[Path, object]) -> None:
    """The C repeats the Python controller's arithmetic (sequential sums, the same elimination
    in the Newton start, CasADi's generated F): the inputs are equal to the last bit over the
    whole run, including the windows where the input sits at its bound and C/GMRES amplifies
    any rounding difference by up to 1e11."""
    root, b = bundle
    assert b.kind.tolerance == 1e-5  # type: ignore[attr-defined]
    code, n, worst = _replay(root, "test_vectors.csv")
    assert n == 20000 and code == 0
    assert worst == 0.0


def test_a_perturbed_vector_fails(bundle: tuple[Path, object]) -> None:
    root, b = bundle
    lines = (root / "test_vectors.csv").read_text().splitlines()
    cells = lines[500].split(",")
    cells[-1] = repr(float(cells[-1]) + 0.05)
    lines[500] = ",".join(cells)
    (root / "bad.csv").write_text("\n".join(lines[:600]) + "\n")
    code, n, worst = _replay(root, "bad.csv")
    assert code == 1 and worst >= 0.04


def test_closed_loop_example_damps_like_python(bundle: tuple[Path, object]) -> None:
    root, _ = bundle
    r = subprocess.run(["./closed_loop", "cl.csv"], cwd=root, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "0 fallbacks" in r.stdout
    data = np.loadtxt(root / "cl.csv", delimiter=",", skiprows=1)
    rec = np.loadtxt(root / "test_vectors.csv", delimiter=",", skiprows=1)
    assert data.shape[0] == rec.shape[0]
    # RK4 plant against the recorded CVODES plant: the same damped oscillation
    assert np.abs(data[:, 1:3] - rec[:, 1:3]).max() < 1e-3
    assert np.all((data[:, 3] >= 0.0) & (data[:, 3] <= 1.0))


def test_cmake_build(bundle: tuple[Path, object], tmp_path: Path) -> None:
    root, _ = bundle
    build = tmp_path / "build"
    # Debug (-O0): the CMake project is checked; the make build of the fixture keeps -O2
    r = subprocess.run(["cmake", "-S", str(root), "-B", str(build), "-DCMAKE_BUILD_TYPE=Debug"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run(["cmake", "--build", str(build)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run(
        [str(build / "replay"), str(root / "test_vectors.csv")], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stdout + r.stderr
