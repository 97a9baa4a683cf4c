"""The deployment files (docker/): no Docker engine runs here, so these check that the files
parse, reference paths that exist in the build context and are not excluded from it, use the
same entry point as `make serve`, run as a non-root user in a multi-stage build, and that the
image's health check command works against a real server (with the token, and fails without)."""

from __future__ import annotations

import fnmatch
import json
import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    out: list[tuple[str, str]] = []
    buf = ""
    for line in path.read_text().splitlines():
        if not buf and (not line.strip() or line.lstrip().startswith("#")):
            continue
        buf += line.rstrip()
        if buf.endswith("\\"):
            buf = buf[:-1] + " "
            continue
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def stages(ins: list[tuple[str, str]]) -> list[list[tuple[str, str]]]:
    out: list[list[tuple[str, str]]] = []
    for word, rest in ins:
        if word == "FROM":
            out.append([])
        out[-1].append((word, rest))
    return out


def ignored(rel: str, patterns: list[str]) -> bool:
    return any(fnmatch.fnmatch(rel, p) or rel.startswith(p.rstrip("/") + "/") for p in patterns)


def compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def test_compose_parses_and_references_what_exists() -> None:
    c = compose()
    assert {"api", "postgres"} <= set(c["services"])
    api = c["services"]["api"]
    context = (DOCKER / api["build"]["context"]).resolve()
    assert context == ROOT
    assert (context / api["build"]["dockerfile"]).is_file()
    declared = set(c["volumes"])
    for svc in c["services"].values():
        for v in svc.get("volumes", []):
            name = v.split(":")[0]
            assert name in declared, v  # named volumes only: no host path from the compose file
    assert api["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert "pg_isready" in " ".join(c["services"]["postgres"]["healthcheck"]["test"])
    env = api["environment"]
    url = env["MPC_STUDIO_DATABASE_URL"]
    assert url.startswith("postgresql+psycopg://") and "@postgres:5432/" in url
    assert env["MPC_STUDIO_TOKEN"].startswith("${MPC_STUDIO_TOKEN:?")  # compose refuses to start without one
    assert c["services"]["postgres"]["environment"]["POSTGRES_DB"] == url.rsplit("/", 1)[1]
    assert all(p.startswith("127.0.0.1:") for p in api["ports"])  # published on the host's loopback only


def test_compose_runs_the_api_on_a_ray_cluster_of_the_same_image() -> None:
    c = compose()
    svc = c["services"]
    api = svc["api"]
    assert api["environment"]["MPC_STUDIO_EXECUTOR"] == "ray"
    host, port = api["environment"]["MPC_STUDIO_RAY_ADDRESS"].split(":")
    assert host == "ray-head" and api["depends_on"]["ray-head"]["condition"] == "service_healthy"
    head, worker = svc["ray-head"], svc["ray-worker"]
    for s in (head, worker):
        assert s["image"] == api["image"] and s["entrypoint"] == ["ray"] and "--block" in s["command"]
    assert "--head" in head["command"] and f"--port={port}" in head["command"]
    assert f"--address={host}:{port}" in worker["command"]
    assert worker["depends_on"]["ray-head"]["condition"] == "service_healthy"
    assert "ray" in " ".join(head["healthcheck"]["test"])


def test_dockerfile_is_multi_stage_non_root_with_a_health_check() -> None:
    ins = instructions(DOCKER / "Dockerfile")
    st = stages(ins)
    assert len(st) >= 2 and all("slim" in s[0][1] for s in st)
    final = st[-1]
    users = [rest for word, rest in final if word == "USER"]
    assert users and users[-1] not in ("root", "0")
    health = " ".join(rest for word, rest in final if word == "HEALTHCHECK")
    assert "/api/health" in health and "Authorization" in health and "MPC_STUDIO_TOKEN" in health
    envs = " ".join(rest for word, rest in final if word == "ENV")
    assert "MPC_STUDIO_HOST=0.0.0.0" in envs and "MPC_STUDIO_DATA_DIR=/data" in envs


def test_the_image_runs_the_same_entry_point_as_make_serve() -> None:
    ins = instructions(DOCKER / "Dockerfile")
    final = stages(ins)[-1]
    entry = json.loads(next(rest for word, rest in final if word == "ENTRYPOINT"))
    cmd = json.loads(next(rest for word, rest in final if word == "CMD"))
    make = (ROOT / "Makefile").read_text()
    recipe = re.search(r"^serve:.*\n\t(.+)$", make, re.M)
    assert recipe
    make_cmd = shlex.split(recipe.group(1))
    assert Path(make_cmd[0]).name == entry[0] == "mpc-studio" and make_cmd[1:] == cmd == ["serve"]
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["mpc-studio"] == "server.cli:main"
    assert compose()["services"]["api"]["command"] == cmd


def test_copied_paths_exist_and_are_not_dockerignored() -> None:
    patterns = [p.strip() for p in (ROOT / ".dockerignore").read_text().splitlines() if p.strip() and not p.startswith("#")]
    assert ".venv" in patterns and "data" in patterns and ".git" in patterns
    ins = instructions(DOCKER / "Dockerfile")
    copies = [rest for word, rest in ins if word == "COPY" and "--from=" not in rest]
    assert copies
    for rest in copies:
        parts = [p for p in rest.split() if not p.startswith("--")]
        for src in parts[:-1]:
            assert (ROOT / src).exists(), src
            assert not ignored(src, patterns), src
    # the install uses the pinned constraints and an extra that exists
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    run = " ".join(rest for word, rest in ins if word == "RUN")
    m = re.search(r"-c constraints\.txt -e \"\.\[([\w,]+)\]\"", run)
    assert m
    wanted = m.group(1).split(",")
    assert set(wanted) <= set(extras)
    deps = [d for e in wanted for d in extras[e]]
    assert any("psycopg" in d for d in deps) and any(d.startswith("ray") for d in deps)


def test_the_health_check_command_works_against_a_real_server(make_server, tmp_path: Path) -> None:
    token = "t0ken-for-the-health-check"
    s = make_server(env={"MPC_STUDIO_TOKEN": token})
    final = stages(instructions(DOCKER / "Dockerfile"))[-1]
    health = next(rest for word, rest in final if word == "HEALTHCHECK")
    argv = json.loads(health[health.index("CMD") + 3 :].strip())
    assert argv[0] == "python"
    port = s.url.rsplit(":", 1)[1]
    base = {k: v for k, v in os.environ.items() if not k.startswith("MPC_STUDIO_")}
    ok = subprocess.run([sys.executable, *argv[1:]], env={**base, "MPC_STUDIO_PORT": port, "MPC_STUDIO_TOKEN": token}, capture_output=True, timeout=30)
    assert ok.returncode == 0, ok.stderr
    bad = subprocess.run([sys.executable, *argv[1:]], env={**base, "MPC_STUDIO_PORT": port, "MPC_STUDIO_TOKEN": "wrong"}, capture_output=True, timeout=30)
    assert bad.returncode != 0 and b"401" in bad.stderr
