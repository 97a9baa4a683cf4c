"""What the routers share: the service dependency, problem resolution and limits."""

from __future__ import annotations

import functools
import re
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, Response

from problems import library_names, library_path
from solvers import ProblemError, apply_overrides, load_problem
from solvers.spec import ProblemBase, with_variant

from ..config import Settings
from ..service import RunService
from ..store import codec

LIBRARY_REF = re.compile(r"^[A-Za-z0-9_.\-]+(:[A-Za-z0-9_.\-]+)?$")


def get_service(request: Request) -> RunService:
    return request.app.state.service


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


ServiceDep = Annotated[RunService, Depends(get_service)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


class NotFound(HTTPException):
    def __init__(self, what: str) -> None:
        super().__init__(404, detail=what)


def resolve_problem(ref: str | dict[str, Any], overrides: dict[str, Any] | None, settings: Settings, where: str = "problem") -> tuple[ProblemBase, str]:
    """The validated problem (overrides applied) and its reference text. A string is only
    ever a library reference: file paths are never opened from a request."""
    if isinstance(ref, str):
        if not LIBRARY_REF.match(ref):
            raise ProblemError("expected a library reference name[:variant]", where)
        name, _, variant = ref.partition(":")
        if name not in library_names():
            raise ProblemError(f"unknown library problem {name!r}; library: {', '.join(library_names())}", where)
        try:
            problem = _library_problem(name, variant, library_path(name).stat().st_mtime_ns).model_copy(deep=True)
        except ProblemError as err:
            raise ProblemError([(p or where, m) for p, m in err.issues]) from None
        text = ref
    else:
        precheck_size(ref, settings, where)
        problem = load_problem(ref)
        text = "inline"
    if overrides:
        problem = apply_overrides(problem, overrides)
    if (isinstance(ref, str) and ":" in ref) or overrides:
        # the variants describe alternatives to the base problem, not to what runs: applied
        # to a changed problem they can be invalid (double_integrator:lqr_terminal makes its
        # lp variant so), and the worker validates what it gets
        problem = problem.model_copy(update={"variants": {}})
    check_limits(problem, settings)
    return problem, text


@functools.lru_cache(maxsize=256)
def _library_problem(name: str, variant: str, mtime_ns: int) -> ProblemBase:
    """A library problem (with its variant), validated once per file version: every request
    for dc_servo:sine used to parse and validate the file and the variant again (a Riccati
    equation, a Kalman filter, a scene check each time), 7 ms of the API's CPU apiece."""
    problem = load_problem(library_path(name))
    if variant:
        try:
            problem = with_variant(problem, variant)
        except ProblemError as err:
            raise ProblemError([(p or "", m) for p, m in err.issues]) from None
    return problem


def member_problem(base: ProblemBase, overrides: dict[str, Any], settings: Settings) -> ProblemBase:
    """A batch member: the validated base problem with the member's overrides (validated once)."""
    problem = apply_overrides(base, overrides).model_copy(update={"variants": {}})
    check_limits(problem, settings)
    return problem


def precheck_size(doc: dict[str, Any], settings: Settings, where: str) -> None:
    """Refuse oversize inline problems before validating them (validation solves Riccati
    equations, whose cost grows with the cube of the state count)."""
    model = doc.get("model") if isinstance(doc, dict) else None
    ctrl = doc.get("controller") if isinstance(doc, dict) else None
    if isinstance(model, dict):
        for key in ("A", "den", "states"):
            value = model.get(key)
            if isinstance(value, list) and len(value) > settings.max_states:
                raise ProblemError(f"{len(value)} rows exceed the server's limit of {settings.max_states} states (MPC_STUDIO_MAX_STATES)", f"{where}.model.{key}" if where != "problem" else f"model.{key}")
    if isinstance(ctrl, dict) and isinstance(ctrl.get("horizon"), int) and ctrl["horizon"] > settings.max_horizon:
        raise ProblemError(f"{ctrl['horizon']} exceeds the server's limit of {settings.max_horizon} (MPC_STUDIO_MAX_HORIZON)", "controller.horizon")


def check_limits(problem: ProblemBase, settings: Settings) -> None:
    """The server's size limits, checked before a run is queued."""
    from solvers.linear.model import build_model

    issues: list[tuple[str, str]] = []
    c = getattr(problem, "controller", None)
    sim = getattr(problem, "simulation", None)
    if getattr(problem, "kind", "") == "linear":
        nx = build_model(problem).nx  # type: ignore[arg-type]
        if nx > settings.max_states:
            issues.append(("model", f"{nx} states exceed the server's limit of {settings.max_states} (MPC_STUDIO_MAX_STATES)"))
    elif getattr(problem, "kind", "") == "nonlinear":
        nx = len(problem.model.states)  # type: ignore[attr-defined]
        if nx > settings.max_states:
            issues.append(("model.states", f"{nx} states exceed the server's limit of {settings.max_states} (MPC_STUDIO_MAX_STATES)"))
    if c is not None and c.horizon > settings.max_horizon:
        issues.append(("controller.horizon", f"{c.horizon} exceeds the server's limit of {settings.max_horizon} (MPC_STUDIO_MAX_HORIZON)"))
    if c is not None and sim is not None:
        steps = round(sim.duration / c.ts)
        if steps > settings.max_sim_steps:
            issues.append(("simulation.duration", f"{steps} simulation steps exceed the server's limit of {settings.max_sim_steps} (MPC_STUDIO_MAX_SIM_STEPS)"))
    if issues:
        raise ProblemError(issues)


def problem_json(problem: ProblemBase) -> dict[str, Any]:
    return problem.model_dump(mode="json", exclude_none=True)


#: the OpenAPI description of a JSON object answered by ``json_object``
JSON_OBJECT = {"content": {"application/json": {"schema": {"type": "object"}}}}


def json_object(payload: dict[str, Any]) -> Response:
    """A JSON answer rendered by json.dumps straight away (strict JSON: the store holds
    nothing else). FastAPI's own rendering of a returned dict walks it with
    jsonable_encoder first: 13 ms instead of 1 ms for a page of 50 runs, on the interpreter
    that also feeds the streams, which made GET /api/runs slow under load."""
    return Response(codec.dumps(payload), media_type="application/json")

