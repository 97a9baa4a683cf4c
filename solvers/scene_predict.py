"""Poses of a controller's prediction: where the scene's bodies would go along the horizon.

``predicted_paths(poser, predicted_x, predicted_u)`` poses every predicted state of one
sample with the scene's :class:`~solvers.scene.ScenePoser` and returns, per body, the path
of its position over the horizon: ``{body name: [[x, y, z], ...]}`` (j = 0..N; a line's
path is the path of its last point, e.g. a pendulum's tip). The viewers draw it as the
"predicted trajectory" (server.views.viewer reads a sample's ``predicted_poses`` key when a
worker attaches it). Pure: no state, nothing but the poser's CasADi function.

``u`` along the horizon is ``predicted_u[j]`` (held at the last one for j = N) and ``t`` is
``t0 + j ts``; a prediction whose state width is not the poser's gives ``{}`` (a linear
controller's augmented or deviation states are not the plant's).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .scene import ScenePoser


def predicted_paths(
    poser: ScenePoser,
    predicted_x: Any,
    predicted_u: Any = None,
    t0: float = 0.0,
    ts: float = 0.0,
) -> dict[str, list[list[float]]]:
    """The path of every body over the horizon (see the module docstring)."""
    if predicted_x is None:
        return {}
    X = np.asarray(predicted_x, float)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] != poser.nx:
        return {}
    U = None if predicted_u is None else np.asarray(predicted_u, float)
    if U is not None and (U.ndim != 2 or U.shape[0] == 0):
        U = None
    # one call of the poser's CasADi function on all horizon columns (CasADi maps a function
    # over the columns of wider inputs), not one call per predicted state
    M = X.shape[0]
    Xc = X.T
    Uc = np.zeros((poser.nu, M))
    if U is not None and poser.nu:
        idx = np.minimum(np.arange(M), U.shape[0] - 1)
        ua = U[idx, : poser.nu]
        Uc[: ua.shape[1], :] = ua.T
    Tc = (t0 + ts * np.arange(M)).reshape(1, M)
    vals = np.asarray(poser.fn(Xc, Uc, Tc), float).reshape(-1, M)
    out: dict[str, list[list[float]]] = {}
    i = 0
    for name, key, n in poser.layout:
        if key == "points" and n >= 3:
            out[name] = vals[i + n - 3 : i + n, :].T.tolist()
        elif key == "position":
            out[name] = vals[i : i + 3, :].T.tolist()
        i += n
    return out
