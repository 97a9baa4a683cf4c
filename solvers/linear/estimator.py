"""State estimation for linear MPC.

* ``full_state``: the controller measures the model state.
* ``kalman``: a steady-state Kalman filter in the current (filtered) form, x(k|k) from y(k),
  on the model augmented with output-disturbance integrators on the measured outputs (the
  MPC Toolbox's default disturbance model, which gives offset-free tracking). As in the
  Toolbox (setoutdist 'integrators'), measured outputs are taken in order of decreasing
  output weight and get an integrator unless their weight is zero or the augmented model
  would lose detectability (a plant that already integrates, such as the DC servo, gets none
  on that output).
  Noise is unit white in scaled units unless given: on each manipulated input (through B),
  on each integrator, and on each measured output.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from ..errors import ProblemError
from ..spec import LinearProblem
from .model import DiscreteModel


def _vec(value, count: int) -> np.ndarray:
    if value is None:
        return np.ones(count)
    if isinstance(value, int | float):
        return np.full(count, float(value))
    return np.asarray(value, float)


def _detectable(A: np.ndarray, C: np.ndarray) -> bool:  # noqa: N803
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if abs(lam) >= 1 - 1e-9:
            M = np.vstack([lam * np.eye(n) - A, C])
            if np.linalg.matrix_rank(M, tol=1e-8 * max(1.0, float(np.linalg.norm(M)))) < n:
                return False
    return True


class KalmanEstimator:
    """Augmented state xa = [x; d_int]; y_m = C_m x + Dv_m v + E d_int."""

    def __init__(self, problem: LinearProblem, model: DiscreteModel) -> None:
        est = problem.controller.estimator
        m = model
        n = m.nx
        meas = m.measured
        Cm = m.C[meas]
        sy = m.output_scales[meas]
        # integrators, one per measured output, kept while the augmented model is detectable
        chosen: list[int] = []
        if est.output_integrators:
            # the MPC Toolbox's rule (setoutdist 'integrators'): measured outputs in order of
            # decreasing output weight (ties by position), one integrator each unless the weight
            # is zero or the augmented model would lose detectability
            w = problem.controller.weights.outputs
            wy = np.ones(m.ny) if w is None else np.broadcast_to(np.asarray(w, float), (m.ny,))
            order = sorted(range(len(meas)), key=lambda i: (-wy[meas[i]], i))
            for i in order:
                if wy[meas[i]] <= 0:
                    continue
                trial = sorted(chosen + [i])
                Aa, Ca = self._augment(m.A, Cm, trial)
                if _detectable(Aa, Ca):
                    chosen = trial
        self.integrators = np.array([meas[i] for i in chosen], dtype=int)  # output indices
        self.integrator_rows = chosen
        Aa, Ca = self._augment(m.A, Cm, chosen)
        ni = len(chosen)
        na = n + ni
        Bu = m.B[:, m.mv]
        su = m.input_scales[m.mv]
        q_u = _vec(est.process_noise, len(m.mv))
        q_d = _vec(est.integrator_noise, len(meas))[chosen] if ni else np.zeros(0)
        r_y = _vec(est.measurement_noise, len(meas))
        G = np.zeros((na, len(m.mv) + ni))
        G[:n, : len(m.mv)] = Bu * (su * q_u)
        if ni:
            G[n:, len(m.mv) :] = np.diag(sy[chosen] * q_d)
        Qn = G @ G.T + 1e-10 * np.eye(na)
        Rn = np.diag((sy * r_y) ** 2)
        if not _detectable(Aa, Ca):
            raise ProblemError(
                "the model is not detectable from its measured outputs, so no Kalman filter exists",
                "controller.estimator.type",
            )
        try:
            # the Riccati equation python-control's dlqe solves (dare(A', C', G Qn G', Rn) with
            # G = I, by scipy without slycot): P is the a-priori error covariance of the steady state
            P = scipy.linalg.solve_discrete_are(Aa.T, Ca.T, Qn, Rn)
        except (np.linalg.LinAlgError, ValueError) as err:
            raise ProblemError(f"the Kalman filter's Riccati equation failed: {err}", "controller.estimator") from None
        self.P = P
        self.M = P @ Ca.T @ np.linalg.inv(Ca @ P @ Ca.T + Rn)  # current-form (measurement update) gain
        self.Aa, self.Ca = Aa, Ca
        self.Ba = np.vstack([m.B, np.zeros((ni, m.B.shape[1]))])
        self.Dm = m.D[meas]
        self.n, self.na = n, na
        self.model = m
        self.xp = np.zeros(na)

    @staticmethod
    def _augment(A, Cm, chosen):  # noqa: N803
        n, ni = A.shape[0], len(chosen)
        Aa = np.eye(n + ni)
        Aa[:n, :n] = A
        E = np.zeros((Cm.shape[0], ni))
        for k, i in enumerate(chosen):
            E[i, k] = 1.0
        return Aa, np.hstack([Cm, E])

    def reset(self, x0: np.ndarray | None) -> None:
        self.xp = np.zeros(self.na)
        if x0 is not None:
            self.xp[: len(x0)] = x0

    def correct(self, y: np.ndarray, v: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Measurement update: returns (x(k|k), d(k|k) per output)."""
        m = self.model
        yhat = self.Ca @ self.xp
        if v is not None and len(m.md):
            yhat = yhat + self.Dm[:, m.md] @ v
        xa = self.xp + self.M @ (y - yhat)
        self.xa = xa
        d = np.zeros(m.ny)
        if len(self.integrators):
            d[self.integrators] = xa[self.n :]
        return xa[: self.n], d

    def predict(self, u: np.ndarray, v: np.ndarray | None) -> None:
        m = self.model
        w = np.zeros(m.B.shape[1])
        w[m.mv] = u
        if v is not None and len(m.md):
            w[m.md] = v
        self.xp = self.Aa @ self.xa + self.Ba @ w


class FullStateEstimator:
    integrators = np.zeros(0, dtype=int)

    def __init__(self, model: DiscreteModel) -> None:
        self.model = model

    def reset(self, x0: np.ndarray | None) -> None:  # stateless
        return None

    def correct(self, x: np.ndarray, v: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        return x, np.zeros(self.model.ny)

    def predict(self, u: np.ndarray, v: np.ndarray | None) -> None:
        return None


def make_estimator(problem: LinearProblem, model: DiscreteModel):
    if problem.controller.estimator.type == "kalman":
        return KalmanEstimator(problem, model)
    return FullStateEstimator(model)
