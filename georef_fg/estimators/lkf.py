"""LKF: the thesis's linear Kalman filter on the pose information only (Simon 2006, pp. 124 ff.).

Same state (t, theta, v_t, v_theta), initialisation and constant-velocity prediction as the IEKF
(georef_fg.estimators.state); measurement z_k = [t, theta] + e (thesis Eq. 5.16), linear, with the angle residual
wrapped, sigmas from `Epoch.pose_obs`; Joseph-form update. Epochs without pose information are pure predictions.
Output per epoch: the filtered pose (world m, rad) and its 6x6 covariance [e, n, u, omega, phi, kappa].
"""
from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np

from georef_fg.checkpoint import checkpoint_of
from georef_fg.conventions import FloatArray, wrap_angle
from georef_fg.errors import EstimationError
from georef_fg.estimators.base import (Epoch, EstimationContext, EstimationResult, PoseObservation,
                                       ProgressCallback)
from georef_fg.estimators.state import (StateLayout, SystemModel, effective_dt, initial_covariance,
                                        initial_state, pose_observation_matrix, pose_residual)

log = logging.getLogger(__name__)


def pose_update(layout: StateLayout, x: FloatArray, P: FloatArray, obs: PoseObservation
                ) -> tuple[FloatArray, FloatArray]:
    """Kalman update with one pose observation, Joseph form.

    The Joseph form (I - KH) P (I - KH)^T + K R K^T keeps P symmetric positive semi-definite under rounding
    (the simple (I - KH) P does not), which matters over thousands of epochs with sigma ratios of 1e3.
    """
    H = pose_observation_matrix(layout)
    r_diag = np.empty(6)
    r_diag[:3] = obs.sigma_position_m**2
    r_diag[3:] = obs.sigma_orientation_rad**2
    R = np.diag(r_diag)
    y = pose_residual(obs.t, obs.theta, x[layout.pos], x[layout.rot])
    PHt = P[:, layout.pose]
    S = P[layout.pose, layout.pose] + R
    K = np.linalg.solve(S, PHt.T).T
    xn = x + K @ y
    xn[layout.rot] = wrap_angle(xn[layout.rot])
    IKH = np.eye(layout.dim) - K @ H
    Pn = IKH @ P @ IKH.T + K @ R @ K.T
    return xn, 0.5 * (Pn + Pn.T)


class LKF:
    """Linear Kalman filter on the pose information (registry name `lkf`)."""

    name = "lkf"

    def run(self, epochs: Sequence[Epoch], ctx: EstimationContext,
            progress: ProgressCallback | None = None) -> EstimationResult:
        """Filter the epochs in order; progress(1) is called after each epoch (tqdm.update style)."""
        cfg = ctx.config
        layout = StateLayout()
        system = SystemModel(cfg.process, ctx.dt_s)
        use_pose = cfg.use_pose_information
        K = len(epochs)
        times = np.empty(K)
        pos = np.empty((K, 3))
        eul = np.empty((K, 3))
        covs = np.empty((K, 6, 6))
        used = np.zeros(K, dtype=bool)
        ck = checkpoint_of(ctx)                  # epoch checkpoints (georef_fg.checkpoint); no-op object if none
        start = time.perf_counter() - ck.runtime_before_s
        x = initial_state(layout, ctx.initial)
        P = initial_covariance(layout, cfg.initial)
        t_prev = None
        out = {"times": times, "pos": pos, "eul": eul, "covs": covs, "used": used}
        k0 = ck.restore(out)                     # resumed: outputs [0, k0) and the state after epoch k0
        if k0:
            x, P, t_prev = ck.state["x"], ck.state["P"], ck.state["t_prev"]
        for k, ep in enumerate(epochs):
            if k < k0:
                continue
            if t_prev is not None:
                x, P = system.predict(layout, x, P, effective_dt(t_prev, ep.time_s, ctx.dt_s))
            t_prev = ep.time_s
            if use_pose and ep.pose_obs is not None:
                x, P = pose_update(layout, x, P, ep.pose_obs)
                used[k] = True
            if not np.all(np.isfinite(x)):
                raise EstimationError("state is not finite", "lkf", epoch=ep.index, variable="x")
            times[k] = ep.time_s
            pos[k] = x[layout.pos]
            eul[k] = x[layout.rot]
            covs[k] = P[layout.pose, layout.pose]
            if ck.due(k + 1):
                ck.save(k + 1, out, {"x": x, "P": P, "t_prev": t_prev})
            if progress is not None:
                progress(1)
        runtime = time.perf_counter() - start - getattr(ck, "save_s", 0.0)   # checkpoint writes: not estimator time
        log.debug("lkf: %d epochs, %d with pose information, %.3f s", K, int(used.sum()), runtime)
        zeros = np.zeros(K, dtype=int)
        return EstimationResult(
            name=self.name, times_s=times, positions=pos, euler_rad=eul, covariances=covs,
            n_points=zeros, n_planes=zeros.copy(), iterations=np.ones(K, dtype=int), runtime_s=runtime,
            complete=True, diagnostics={"pose_information_used": used},
            assigned_plane_ids=tuple(frozenset() for _ in range(K)))
