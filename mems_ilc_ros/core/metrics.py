"""Trial scores, in um. Which samples count:

* rms_10hz_um: r - y at the camera instants k = N, 2N, ..., K whose frame was accepted (what the
  camera sees, measurement noise included, as in the paper's 10 Hz figures).
* rms_100hz_um, max_abs_100hz_um: r - x (ground truth) at the ground-truth instants k = M, 2M, ..., K.
* rms_estimator_um: x(k|kf) - x (ground truth) at the ground-truth instants (estimator mode only).

The instant k = 0 is never scored: every trial starts from rest, x(0) = 0, before any input
has acted, so its error is fixed by the reference and not by the controller.
"""
from __future__ import annotations

import numpy as np


def _rms(a):
    a = np.asarray(a, dtype=float)
    return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")


def trial_metrics(r, x_true, y_frames, n_per_frame, n_per_truth, x_est=None):
    """Scores per stage. r, x_true, x_est: (n, K+1); y_frames: (n, F) at k = 0, N, ... (NaN rejected)."""
    r = np.atleast_2d(r)
    x_true = np.atleast_2d(x_true)
    n = r.shape[0]
    truth_idx = np.arange(n_per_truth, r.shape[1], n_per_truth)
    frame_idx = np.arange(0, r.shape[1], n_per_frame)
    out = []
    for i in range(n):
        e_frames = r[i, frame_idx] - y_frames[i]
        e_frames = e_frames[1:][np.isfinite(e_frames[1:])]
        e_truth = r[i, truth_idx] - x_true[i, truth_idx]
        m = {
            "rms_10hz_um": _rms(e_frames),
            "rms_100hz_um": _rms(e_truth),
            "max_abs_100hz_um": float(np.max(np.abs(e_truth))),
            "rms_estimator_um": None if x_est is None else _rms(x_est[i, truth_idx] - x_true[i, truth_idx]),
        }
        out.append(m)
    return out
