"""The ``mpc-studio`` command line: validate, run, qp, export, serve, rerun-live.

PROBLEM is a .toml/.json file or a library reference ``name[:variant]``. Bad input (an
invalid problem, an unknown override path, an unreadable file) prints what is wrong, with
the field path, and exits with code 2; it never prints a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

# The numerical imports (numpy, solvers) happen inside the commands: `serve` must set the
# thread-pool variables below before numpy loads its BLAS (see single_threaded_numerics).

EXIT_BAD_INPUT = 2


def single_threaded_numerics() -> None:
    """One BLAS/OpenMP thread in this process (and the workers it spawns), unless the user
    set the variables. The server computes nothing itself, and its workers get their
    parallelism from running one job each: OpenBLAS's idle threads spin, which on small
    problems doubles the CPU time of a run and takes the cores from the workers (measured
    in benchmarks/RESULTS.md, "Server"). Must run before numpy is imported."""
    from server.jobs.local import THREAD_VARS  # no numerics imported by this

    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")


def _parse_value(text: str) -> Any:
    """JSON when it parses (numbers, lists, objects, true/false), else the plain string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _overrides(pairs: list[str]) -> dict[str, Any]:
    from solvers import ProblemError

    out: dict[str, Any] = {}
    for item in pairs:
        path, sep, value = item.partition("=")
        if not sep or not path:
            raise ProblemError(f"--set expects path=value, got {item!r}", "")
        out[path.strip()] = _parse_value(value.strip())
    return out


def _load(args: argparse.Namespace):
    from solvers import apply_overrides, load_problem

    problem = load_problem(args.problem)
    sets = _overrides(getattr(args, "set", None) or [])
    return apply_overrides(problem, sets) if sets else problem


def cmd_validate(args: argparse.Namespace) -> int:
    p = _load(args)
    c = p.controller
    m: Any
    if p.kind == "nonlinear":
        from solvers.nonlinear.model import build_model as build_nonlinear

        m = build_nonlinear(p.model)
        detail = f"horizon time {c.horizon_time if c.horizon_time is not None else c.horizon * c.ts:g} s, mode {c.mode}, solver {c.solver}"
    elif p.kind == "nonsmooth":
        from solvers.nonsmooth.problem import model_pss

        m = model_pss(p.model)
        o = c.solver_options
        regions = " + ".join(str(sub.n_f) for sub in m.subsystems)
        detail = (
            f"horizon time {c.horizon_time if c.horizon_time is not None else c.horizon * c.ts:g} s, mode {c.mode}, "
            f"{o.discretization} with {o.finite_elements} elements x {o.stages} {o.scheme} stages; "
            f"PSS ({m.form}): {len(m.subsystems)} subsystem(s), regions {regions}"
        )
        if m.clock is not None:
            detail += ", time-freezing (clock and speed of time added)"
    else:
        from solvers.linear.model import build_model

        m = build_model(p)
        detail = f"control horizon {c.control_horizon or c.horizon}, solver {c.solver}"
    print(f"ok: {p.name} ({p.kind}) - {p.title}")
    print(
        f"  states {m.nx} ({', '.join(m.state_names)}), inputs {len(m.input_names)} ({', '.join(m.input_names)}), outputs {m.ny} ({', '.join(m.output_names)})"
    )
    print(f"  ts {c.ts:g} s, horizon {c.horizon}, {detail}")
    if p.variants:
        print(f"  variants: {', '.join(p.variants)}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from server.versions import versions
    from solvers import closed_loop, metrics

    p = _load(args)
    traj = closed_loop(p)
    m = metrics(traj, p)
    doc = {
        "problem": p.model_dump(mode="json", exclude_none=True),
        "trajectory": traj.to_dict(predictions=not args.no_predictions),
        "metrics": m,
        "versions": versions(),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, allow_nan=False))
    statuses = {s: traj.status.count(s) for s in sorted(set(traj.status))}
    print(f"{p.name}: {traj.n} steps, statuses {statuses}")
    for key in (
        "cost",
        "max_violation",
        "settling_time_s",
        "steady_state_error",
        "solve_time_p50_s",
        "solve_time_p95_s",
    ):
        if key in m:
            val = m[key]
            print(f"  {key:20s} {'n/a' if val is None else f'{val:.6g}'}")
    print(f"wrote {out}")
    return 0


def read_trajectory(path: str) -> dict[str, Any]:
    """A trajectory JSON: ``mpc-studio run``'s output (its ``trajectory``) or GET
    /api/runs/{id}/trajectory's body."""
    from solvers import ProblemError

    try:
        doc = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ProblemError(f"{path} is not JSON: {err}", "--trajectory") from None
    if isinstance(doc, dict) and isinstance(doc.get("trajectory"), dict):
        doc = doc["trajectory"]
    if not isinstance(doc, dict) or not all(k in doc for k in ("t", "meas", "u")):
        raise ProblemError(f"{path} holds no trajectory (t, meas and u are needed)", "--trajectory")
    return doc


def cmd_export(args: argparse.Namespace) -> int:
    from solvers.codegen import check_exportable, export

    p = _load(args)
    check_exportable(p)  # before a closed-loop run: a refusal is immediate
    traj = read_trajectory(args.trajectory) if args.trajectory else None
    bundle = export(p, traj)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(bundle.to_zip())
    print(f"{p.name}: {bundle.kind.solver} bundle {bundle.folder}/ ({len(bundle.files)} files), replay tolerance {bundle.kind.tolerance:g}")
    print(f"wrote {out}")
    return 0


def _print_matrix(name: str, M: np.ndarray, rows: list[str] | None, cols: list[str] | None) -> None:
    print(f"{name} ({M.shape[0]} x {M.shape[1] if M.ndim > 1 else 1}):")
    if M.size == 0:
        print("  (empty)")
        return
    M2 = M.reshape(M.shape[0], -1)
    if cols:
        print("  " + " " * 14 + "".join(f"{c[:12]:>13s}" for c in cols))
    for i, row in enumerate(M2):
        label = (rows[i] if rows and i < len(rows) else f"[{i}]")[:14]
        print(f"  {label:14s}" + "".join(f"{v:13.6g}" for v in row))


def cmd_qp(args: argparse.Namespace) -> int:
    import numpy as np

    from solvers import ProblemError
    from solvers.linear import condensed_qp

    p = _load(args)

    if p.kind != "linear":
        raise ProblemError("the condensed QP exists for linear problems", "kind")
    params = tuple(args.parameters.split(",")) if args.parameters else None
    qp = condensed_qp(p, params)
    if args.json:
        print(
            json.dumps(
                {k: getattr(qp, k).tolist() for k in ("H", "F", "Y", "G", "W", "S")}
                | {"z": qp.z_names, "theta": qp.theta_names}
            )
        )
        return 0
    np.set_printoptions(linewidth=200)
    print(f"condensed QP of {p.name}: J = 1/2 z'Hz + theta'F'z + 1/2 theta'Y theta,  G z <= W + S theta")
    print(f"z = [{', '.join(qp.z_names)}]  ({'input increments' if qp.delta_form else 'inputs'})")
    print(f"theta = [{', '.join(qp.theta_names)}]")
    _print_matrix("H", qp.H, qp.z_names, qp.z_names)
    _print_matrix("F", qp.F, qp.z_names, qp.theta_names)
    _print_matrix("Y", qp.Y, qp.theta_names, qp.theta_names)
    _print_matrix("G", qp.G, None, qp.z_names)
    _print_matrix("W", qp.W.reshape(-1, 1), None, None)
    _print_matrix("S", qp.S, None, qp.theta_names)
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from server.app import create_app
    from server.config import Settings

    overrides = {
        k: v for k, v in (("host", args.host), ("port", args.port), ("workers", args.workers)) if v is not None
    }
    try:
        settings = Settings(**overrides)
    except ValidationError as err:
        for e in err.errors():
            print(f"error: {'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(
        f"MPC Studio on http://{settings.host}:{settings.port} (store: {settings.db_url}, {settings.workers} workers)"
    )
    # no permessage-deflate on the stream: compressing every message for every subscriber
    # took half of the API process's time per streamed sample (benchmarks/RESULTS.md, "Server")
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=args.log_level,
        ws_per_message_deflate=False,
    )
    return 0


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 1-65535, got {text!r}")
    return port


def _server_url(text: str) -> str:
    from urllib.parse import urlsplit

    parts = urlsplit(text)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise argparse.ArgumentTypeError(f"expected http://host:port or https://host:port, got {text!r}")
    return text.rstrip("/")


def cmd_rerun_live(args: argparse.Namespace) -> int:
    from server.views.rerun_live import LiveError, run_live

    if args.save is None and args.web_port == args.grpc_port:
        print(f"error: --web-port and --grpc-port are both {args.web_port}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        run_live(
            args.run_id,
            server=args.server,
            token=args.token if args.token is not None else os.environ.get("MPC_STUDIO_TOKEN", ""),
            web_port=args.web_port,
            grpc_port=args.grpc_port,
            save=Path(args.save) if args.save is not None else None,
        )
    except LiveError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="mpc-studio", description="MPC Studio: design, simulate and export MPC controllers"
    )
    sub = ap.add_subparsers(dest="command", required=True)
    v = sub.add_parser("validate", help="validate a problem and print its dimensions")
    v.add_argument("problem", help="a .toml/.json file or a library name[:variant]")
    v.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a field (repeatable)")
    v.set_defaults(func=cmd_validate)
    r = sub.add_parser("run", help="run the closed loop and write the trajectory and metrics as JSON")
    r.add_argument("problem")
    r.add_argument(
        "--set",
        action="append",
        metavar="PATH=VALUE",
        help="override a field (repeatable), e.g. controller.weights.input_rates=[0.5]",
    )
    r.add_argument("--out", required=True, help="output JSON file")
    r.add_argument("--no-predictions", action="store_true", help="leave the predicted trajectories out")
    r.set_defaults(func=cmd_run)
    q = sub.add_parser("qp", help="print the condensed QP matrices (Bemporad's form)")
    q.add_argument("problem")
    q.add_argument("--set", action="append", metavar="PATH=VALUE")
    q.add_argument("--parameters", help="comma-separated parameter blocks: x,d,u_prev,r,v,u_target")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_qp)
    ex = sub.add_parser("export", help="write the controller as a C code bundle (zip) with test vectors")
    ex.add_argument("problem")
    ex.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a field (repeatable)")
    ex.add_argument(
        "--trajectory",
        metavar="RUN.json",
        help="the run whose inputs become the test vectors (mpc-studio run's output or GET /api/runs/{id}/trajectory); default: a fresh closed-loop run",
    )
    ex.add_argument("--out", required=True, help="output .zip")
    ex.set_defaults(func=cmd_export)
    sv = sub.add_parser("serve", help="start the studio server (settings from MPC_STUDIO_* variables)")
    sv.add_argument("--host", help="bind address (default 127.0.0.1; others need MPC_STUDIO_TOKEN)")
    sv.add_argument("--port", type=int)
    sv.add_argument("--workers", type=int)
    sv.add_argument("--log-level", default="info")
    sv.set_defaults(func=cmd_serve)
    from server.views.rerun_live import DEFAULT_GRPC_PORT, DEFAULT_SERVER, DEFAULT_WEB_PORT

    rl = sub.add_parser(
        "rerun-live",
        help="follow a run live in a rerun web viewer (opt-in: binds all interfaces, the viewer page "
        "makes external requests; see docs/recordings.md)",
    )
    rl.add_argument("run_id", metavar="RUN_ID")
    rl.add_argument("--server", type=_server_url, default=DEFAULT_SERVER, help=f"studio URL (default {DEFAULT_SERVER})")
    rl.add_argument("--token", help="the server's token (default: MPC_STUDIO_TOKEN)")
    rl.add_argument(
        "--web-port", type=_port, default=DEFAULT_WEB_PORT, help=f"web viewer port (default {DEFAULT_WEB_PORT})"
    )
    rl.add_argument(
        "--grpc-port", type=_port, default=DEFAULT_GRPC_PORT, help=f"rerun gRPC port (default {DEFAULT_GRPC_PORT})"
    )
    rl.add_argument(
        "--save", metavar="FILE.rrd", help="write the live recording to a file instead (no viewer, no port)"
    )
    rl.set_defaults(func=cmd_rerun_live)
    return ap


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    parser.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
    args = parser.parse_args(argv)
    if args.command == "serve":
        single_threaded_numerics()
    from solvers import ProblemError

    try:
        return int(args.func(args))
    except ProblemError as err:
        for path, msg in err.issues:
            print(f"error: {path}: {msg}" if path else f"error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as err:  # a bug, not bad input: one line unless --debug
        if args.debug:
            raise
        print(f"internal error: {type(err).__name__}: {err} (rerun with --debug for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
