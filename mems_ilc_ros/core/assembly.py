"""Reassembling a trial from the graph's chunked messages (ROS-free: parsed meta and arrays in)."""
from __future__ import annotations

import numpy as np

from .rates import Rates


class AssemblyError(ValueError):
    """A chunk that does not fit the trial it names."""


class TrialBuffer:
    """One (run, trial): applied input, ground truth and frames as they arrive, in any order."""

    def __init__(self, n_stages: int, rates: Rates):
        self.rates = rates
        self.n = n_stages
        steps = rates.steps
        self.u = np.full((n_stages, steps), np.nan)
        self._u_have = np.zeros(steps, bool)
        self.truth = np.full((n_stages, steps + 1), np.nan)
        self._truth_have = np.zeros(len(rates.truth_steps), bool)
        self.frames = np.full((n_stages, len(rates.frame_steps)), np.nan)
        self.scores = np.zeros((n_stages, len(rates.frame_steps)))
        self._frames_have = np.zeros(len(rates.frame_steps), bool)
        self.done_at = None       # wall time the stage reported the trial done
        self.stage_report = {}

    def _check_rows(self, values, what):
        if values.shape[0] != self.n:
            raise AssemblyError(f"{what}: {values.shape[0]} stages, expected {self.n}")

    def add_applied(self, start: int, values: np.ndarray):
        self._check_rows(values, "applied voltage")
        end = start + values.shape[1]
        if start < 0 or end > self.rates.steps:
            raise AssemblyError(f"applied voltage samples {start}..{end} outside 0..{self.rates.steps}")
        self.u[:, start:end] = values
        self._u_have[start:end] = True

    def add_truth(self, start: int, values: np.ndarray):
        """values (n, m) at ground-truth grid indices start .. start+m-1."""
        self._check_rows(values, "ground truth")
        end = start + values.shape[1]
        if start < 0 or end > len(self.rates.truth_steps):
            raise AssemblyError(f"ground truth samples {start}..{end} outside the trial")
        self.truth[:, self.rates.truth_steps[start:end]] = values
        self._truth_have[start:end] = True

    def add_frame(self, frame: int, x_um: np.ndarray, score: np.ndarray):
        if not 0 <= frame < len(self.rates.frame_steps):
            raise AssemblyError(f"frame {frame} outside 0..{len(self.rates.frame_steps) - 1}")
        if x_um.shape != (self.n,):
            raise AssemblyError(f"frame {frame}: {x_um.shape[0]} stages, expected {self.n}")
        self.frames[:, frame] = x_um
        self.scores[:, frame] = score
        self._frames_have[frame] = True

    @property
    def u_complete(self) -> bool:
        return bool(self._u_have.all())

    @property
    def truth_complete(self) -> bool:
        return bool(self._truth_have.all())

    @property
    def frames_received(self) -> int:
        return int(self._frames_have.sum())

    @property
    def frames_expected(self) -> int:
        return len(self._frames_have)

    @property
    def frames_complete(self) -> bool:
        return bool(self._frames_have.all())

    def missing_frames(self) -> list:
        return [int(i) for i in np.flatnonzero(~self._frames_have)]

    def rejected_frames(self) -> int:
        """Frames received with a rejected match (NaN) for any stage."""
        return int(np.isnan(self.frames[:, self._frames_have]).any(axis=0).sum())

    def unsafe_applied(self, v_max: float) -> int:
        """Received applied-voltage samples that are non-finite or outside [0, v_max]."""
        u = self.u[:, self._u_have]
        return int(np.count_nonzero(~np.isfinite(u) | (u < 0) | (u > v_max)))
