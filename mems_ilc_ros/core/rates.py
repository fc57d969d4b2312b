"""The control grid of a trial and how the camera (N = f_i / f_c, eq. 6) and the ground truth sample it."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .references import TimeGrid


@dataclass
class Rates:
    """The control grid and how the camera and ground truth sample it."""

    grid: TimeGrid
    n_per_frame: int   # N = f_i / f_c
    n_per_truth: int   # f_i / f_g

    @classmethod
    def from_params(cls, p: dict):
        grid = TimeGrid(p["control_rate_hz"], p["duration_s"])
        return cls(grid, int(round(p["control_rate_hz"] / p["camera_rate_hz"])),
                   int(round(p["control_rate_hz"] / p["ground_truth_rate_hz"])))

    @property
    def steps(self) -> int:
        return self.grid.steps

    @property
    def frame_steps(self) -> np.ndarray:
        """Control steps k of the camera triggers: 0, N, 2N, ..., K."""
        return np.arange(0, self.steps + 1, self.n_per_frame)

    @property
    def truth_steps(self) -> np.ndarray:
        return np.arange(0, self.steps + 1, self.n_per_truth)


def tick_steps(p: dict, rates: Rates, images_read=lambda: False) -> int:
    """Control steps one tick of stage_node advances, given its parameters p (and control_rate_hz).

    At real time (real_time_factor > 0): tick_s. As fast as it goes (0): fast_tick_s (0: tick_s), never
    less than tick_s and at most half the trial, so that the trial is seen playing between two ticks;
    but tick_s while frames may travel as images (images_read(), asked only here: stage_node asks
    whether any image topic has a reader), since a tick's frames go out in one burst and a
    best-effort image queue (sensor data QoS) holds 5. Which samples a trial holds, and when, does
    not depend on the tick, only how many messages carry them.
    """
    rate = p["control_rate_hz"]
    steps = max(1, int(round(p["tick_s"] * rate)))
    if p["real_time_factor"] == 0 and p["fast_tick_s"] > 0 and not images_read():
        fast = min(max(1, int(round(p["fast_tick_s"] * rate))), -(-rates.steps // 2))
        steps = max(steps, fast)
    return steps


def frames_to_samples(y_frames: np.ndarray, rates: Rates) -> np.ndarray:
    """Measurements on the control grid (n, K+1): values at the frame steps, NaN elsewhere."""
    y = np.full((y_frames.shape[0], rates.steps + 1), np.nan)
    y[:, rates.frame_steps] = y_frames
    return y
