"""The continuous-time optimal control problem the real-time methods work on.

    minimize   phi(x(t + T), p, t + T) + integral over [t, t + T] of L(x, u, p, tau) dtau
    subject to xdot = f(x, u, p, tau), eq(x, u, p, tau) = 0, lo <= g(x, u, p, tau) <= hi

with T(t) = horizon_time (1 - exp(-alpha t)) when ``controller.horizon_growth = alpha > 0``.

The integrand L is ``cost.stage`` plus the tracking terms of the problem's weights divided by
the nominal step h = horizon_time / N, so that on the full horizon and a step h the discretized
cost (L times the step, summed) is the per-step sum the other transcriptions use; phi is
``cost.terminal`` plus the terminal tracking terms (per step). ``eq`` are the path constraints
with min == max; ``g`` the inequalities: the model's input and state ranges, controller.bounds
(inputs, states, outputs) and the other path constraints. What these methods cannot take
(input-rate weights or bounds, soft constraints, terminal constraints, a discrete model) is
refused by :func:`check_realtime` with the field path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..nonlinear.model import NLModel, vector
from ..nonlinear.ocp import _sqrt_psd
from ..spec import NonlinearProblem


@dataclass
class ContinuousOCP:
    """See the module docstring. Function signatures:

    * ``L(x, u, p, t, r, w) -> scalar`` and ``phi(x, p, t, r, w) -> scalar``, with r the
      reference of the outputs (ny) and w = [wy (ny), wN (ny), wu (nu), ut (nu)] the vector
      weights and input targets (:meth:`weight_vector`);
    * ``f(x, u, p, t) -> xdot``; ``eq(x, u, p, t) -> (n_eq,)``; ``g(x, u, p, t) -> (n_g,)``
      with bounds ``g_lo``, ``g_hi`` (one side may be infinite); ``g_uses_u[i]`` says whether
      row i involves the inputs (pure state rows are harder for C/GMRES).
    """

    model: NLModel
    N: int
    T: float
    alpha: float
    h_nominal: float
    f: ca.Function
    L: ca.Function
    phi: ca.Function
    eq: ca.Function
    g: ca.Function
    g_lo: np.ndarray
    g_hi: np.ndarray
    g_names: list[str]
    g_uses_u: np.ndarray
    n_eq: int
    n_w: int

    @property
    def n_g(self) -> int:
        return len(self.g_lo)

    def horizon(self, t: float) -> float:
        """T(t): the growing horizon, or T."""
        if self.alpha <= 0:
            return self.T
        return self.T * (1.0 - math.exp(-self.alpha * t))  # libm's exp, as the exported C

    def horizon_rate(self, t: float) -> float:
        """dT/dt."""
        if self.alpha <= 0:
            return 0.0
        return self.T * self.alpha * math.exp(-self.alpha * t)

    @staticmethod
    def weight_vector(weights: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([weights["wy"], weights["wN"], weights["wu"], weights["ut"]])


def build_continuous(problem: NonlinearProblem, model: NLModel) -> ContinuousOCP:
    c = problem.controller
    N = c.horizon
    T = c.horizon_time if c.horizon_time is not None else N * c.ts
    h = T / N
    nu, ny = model.nu, model.ny
    x, u, p, t = model.x, model.u, model.p, model.t
    r = ca.SX.sym("r", ny)
    w = ca.SX.sym("w", 2 * ny + 2 * nu)
    wy, wN, wu, ut = w[:ny], w[ny : 2 * ny], w[2 * ny : 2 * ny + nu], w[2 * ny + nu :]
    sy, su = model.output_scales, model.input_scales
    y = model.h(x, u, p, t)
    e = y - r
    track = ca.sumsqr(wy * e / sy) + ca.sumsqr(wu * (u - ut) / su)
    Lq, Lr = _sqrt_psd(c.weights.Q), _sqrt_psd(c.weights.R)
    if Lq is not None:
        track += ca.sumsqr(ca.mtimes(ca.sparsify(ca.DM(Lq)), e))
    if Lr is not None:
        track += ca.sumsqr(ca.mtimes(ca.sparsify(ca.DM(Lr)), u - ut))
    L = track / h
    if c.cost.stage is not None:
        L += model.expression(c.cost.stage, "controller.cost.stage")
    # the terminal output with the inputs at their targets (phi has no u)
    yN = model.h(x, ut, p, t)
    eN = yN - r
    phi = ca.sumsqr(wN * eN / sy)
    LqN = _sqrt_psd(c.weights.Q_terminal) if c.weights.Q_terminal is not None else Lq
    if LqN is not None:
        phi += ca.sumsqr(ca.mtimes(ca.sparsify(ca.DM(LqN)), eN))
    if c.cost.terminal is not None:
        phi += model.expression(c.cost.terminal, "controller.cost.terminal", inputs=False)
    eqs: list[Any] = []
    rows: list[Any] = []
    lo: list[float] = []
    hi: list[float] = []
    names: list[str] = []
    uses: list[bool] = []

    def ineq(e: Any, a: float | None, b: float | None, name: str, with_u: bool) -> None:
        a_ = -np.inf if a is None else float(a)
        b_ = np.inf if b is None else float(b)
        if not (np.isfinite(a_) or np.isfinite(b_)):
            return
        rows.append(e)
        lo.append(a_)
        hi.append(b_)
        names.append(name)
        uses.append(with_u)

    # the model's ranges combined with controller.bounds, inputs first
    for group, sym, signals, (lo_m, hi_m), with_u in (
        ("inputs", u, model.input_names, model.u_bounds, True),
        ("states", x, model.state_names, model.x_bounds, False),
    ):
        for i, n in enumerate(signals):
            b = getattr(c.bounds, group).get(n)
            a_, b_ = lo_m[i], hi_m[i]
            if b is not None:
                a_ = max(a_, -np.inf if b.min is None else b.min)
                b_ = min(b_, np.inf if b.max is None else b.max)
            ineq(sym[i], a_, b_, f"{group}.{n}", with_u)
    dy_du = ca.jacobian(y, u)
    for n, b in c.bounds.outputs.items():
        i = model.output_names.index(n)
        ineq(y[i], b.min, b.max, f"outputs.{n}", not dy_du[i, :].is_zero())
    for i, pc in enumerate(c.constraints):
        where = f"controller.constraints.{i}.expr"
        e = model.expression(pc.expr, where)
        from .. import expr as expressions

        with_u = bool(expressions.names_in(model.trees[where]) & set(model.input_names))
        if pc.min is not None and pc.max is not None and pc.min == pc.max:
            eqs.append(e - pc.min)
        else:
            ineq(e, pc.min, pc.max, pc.name or f"constraints.{i}", with_u)
    args = [x, u, p, t]
    return ContinuousOCP(
        model=model,
        N=N,
        T=T,
        alpha=c.horizon_growth,
        h_nominal=h,
        f=model.f,
        L=ca.Function("L", [x, u, p, t, r, w], [ca.cse(L)]),
        phi=ca.Function("phi", [x, p, t, r, w], [ca.cse(phi)]),
        eq=ca.Function("eq", args, [ca.vertcat(*eqs) if eqs else ca.SX(0, 1)]),
        g=ca.Function("g", args, [ca.vertcat(*rows) if rows else ca.SX(0, 1)]),
        g_lo=np.array(lo, float),
        g_hi=np.array(hi, float),
        g_names=names,
        g_uses_u=np.array(uses, bool),
        n_eq=len(eqs),
        n_w=2 * ny + 2 * nu,
    )


def check_realtime(problem: NonlinearProblem) -> list[tuple[str, str]]:
    """What C/GMRES and ParNMPC cannot take, with field paths (empty for other solvers)."""
    c = problem.controller
    if c.solver not in ("cgmres", "parnmpc"):
        return []
    name = "C/GMRES" if c.solver == "cgmres" else "ParNMPC"
    issues: list[tuple[str, str]] = []
    if problem.model.time == "discrete":
        issues.append(("model.time", f"{name} works on a continuous-time model"))
    if c.mode == "ocp":
        issues.append(("controller.mode", f"{name} is a closed-loop method; use ipopt or sqp_rti for mode = 'ocp'"))
    w = c.weights
    if w.input_rates is not None and np.any(vector(w.input_rates, 1, 0.0) != 0):
        issues.append(
            (
                "controller.weights.input_rates",
                f"{name} has no input-rate terms (a continuous-time cost); set them to 0",
            )
        )
    for n in c.bounds.input_rates:
        issues.append((f"controller.bounds.input_rates.{n}", f"{name} has no input-rate bounds"))
    for group in ("inputs", "states", "outputs"):
        for n, b in getattr(c.bounds, group).items():
            if b.is_soft(group == "outputs"):
                issues.append(
                    (f"controller.bounds.{group}.{n}.soft", f"{name} takes hard constraints only (set soft = false)")
                )
    for i, pc in enumerate(c.constraints):
        if pc.soft:
            issues.append((f"controller.constraints.{i}.soft", f"{name} takes hard constraints only"))
    if c.terminal_constraints:
        issues.append(("controller.terminal_constraints", f"{name} takes no terminal constraints; use a terminal cost"))
    if c.solver == "cgmres":
        for group in ("states", "outputs"):
            for n in getattr(c.bounds, group):
                if group == "states":
                    issues.append(
                        (
                            f"controller.bounds.states.{n}",
                            "C/GMRES takes constraints that involve the inputs only (pure state constraints: use parnmpc or ipopt)",
                        )
                    )
        for i, s in enumerate(problem.model.states):
            if s.min is not None or s.max is not None:
                issues.append(
                    (
                        f"model.states.{i}",
                        "C/GMRES takes constraints that involve the inputs only (state min/max: use parnmpc or ipopt)",
                    )
                )
        issues += _state_only_rows(problem)
    return issues


def _state_only_rows(problem: NonlinearProblem) -> list[tuple[str, str]]:
    """Output bounds and path constraints that name no input (C/GMRES cannot take them: a
    dummy-input equality on a pure state function has no input to act through)."""
    from .. import expr as expressions
    from ..errors import ProblemError
    from ..nonlinear.model import build_model

    try:
        model = build_model(problem.model)
    except ProblemError:
        return []  # reported by the model's own checks
    inputs = set(model.input_names)
    c = problem.controller
    out: list[tuple[str, str]] = []
    outputs = problem.model.outputs
    for n in c.bounds.outputs:
        if n not in model.output_names:
            continue
        i = model.output_names.index(n)
        spec = None if outputs is None else outputs[i]
        uses = False
        if spec is not None and spec.expr is not None:
            uses = bool(expressions.names_in(model.trees[f"model.outputs.{i}.expr"]) & inputs)
        if not uses:
            out.append(
                (
                    f"controller.bounds.outputs.{n}",
                    "C/GMRES takes constraints that involve the inputs only (this output depends on the states alone: use parnmpc or ipopt)",
                )
            )
    for i, pc in enumerate(c.constraints):
        try:
            tree = expressions.parse(pc.expr, model.symbols(), f"controller.constraints.{i}.expr")
        except ProblemError:
            continue
        if not expressions.names_in(tree) & inputs:
            out.append(
                (
                    f"controller.constraints.{i}.expr",
                    "C/GMRES takes constraints that involve the inputs only (use parnmpc or ipopt)",
                )
            )
    return out
