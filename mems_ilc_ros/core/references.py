"""Reference trajectories r(k), k = 0..K, on the control grid (um).

The stage starts every trial at rest, x(0) = 0, so r(0) cannot be tracked: the sample k = 0 is
never scored (see metrics.py). The references themselves are not altered.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass

import numpy as np


class ReferenceError(ValueError):
    """A reference that does not fit the trial."""


@dataclass(frozen=True)
class TimeGrid:
    """The control grid of one trial: K steps of dt, instants t_k = k dt, k = 0..K."""

    control_rate_hz: float
    duration_s: float

    def __post_init__(self):
        if not (self.control_rate_hz > 0 and self.duration_s > 0):
            raise ReferenceError("control_rate_hz and duration_s must be positive")
        k = self.duration_s * self.control_rate_hz
        if abs(k - round(k)) > 1e-6:
            raise ReferenceError(f"duration_s * control_rate_hz = {k} is not a whole number of steps")

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz

    @property
    def steps(self) -> int:
        return int(round(self.duration_s * self.control_rate_hz))

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.steps + 1) * self.dt


def half_sine(grid: TimeGrid, amplitude_um: float) -> np.ndarray:
    """Half-sinusoid over the whole trial: r(t) = A sin(pi t / T) (experiment A: 4 s, 30 um)."""
    return amplitude_um * np.sin(np.pi * grid.t / grid.duration_s)


def offset_sine(grid: TimeGrid, offset_um: float, amplitude_um: float, frequency_hz: float,
                phase_rad: float = 0.0) -> np.ndarray:
    """r(t) = offset + A sin(2 pi f t + phase) (experiments B-D: 25 + 9.5 sin(2 pi 4 t), 2 s)."""
    return offset_um + amplitude_um * np.sin(2 * np.pi * frequency_hz * grid.t + phase_rad)


def from_csv(grid: TimeGrid, path: str) -> np.ndarray:
    """A reference from a CSV file with columns t_s, r_um (a header row is allowed).

    The file must cover exactly the trial: its last time equals duration_s (within half a step).
    Values between its rows are interpolated linearly onto the control grid.
    """
    rows = []
    with open(path, newline="") as fh:
        for i, row in enumerate(csv.reader(fh)):
            if not row or row[0].strip().startswith("#"):
                continue
            try:
                rows.append((float(row[0]), float(row[1])))
            except (ValueError, IndexError):
                if i == 0:
                    continue  # header
                raise ReferenceError(f"{path}: line {i + 1} is not 't_s, r_um': {row!r}") from None
    if len(rows) < 2:
        raise ReferenceError(f"{path}: needs at least two rows of t_s, r_um")
    t, r = np.array(rows).T
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(r)):
        raise ReferenceError(f"{path}: non-finite values")
    if np.any(np.diff(t) <= 0):
        raise ReferenceError(f"{path}: times must increase")
    half = 0.5 * grid.dt
    if abs(t[0]) > half:
        raise ReferenceError(f"{path}: the reference must start at t = 0, starts at {t[0]} s")
    if t[-1] > grid.duration_s + half:
        raise ReferenceError(f"{path}: the reference ({t[-1]} s) is longer than the trial ({grid.duration_s} s)")
    if t[-1] < grid.duration_s - half:
        raise ReferenceError(f"{path}: the reference ({t[-1]} s) is shorter than the trial ({grid.duration_s} s)")
    return np.interp(grid.t, t, r)


def build(grid: TimeGrid, kind: str, *, amplitude_um=0.0, offset_um=0.0, frequency_hz=0.0,
          csv_path="", n_stages=1, phase_step_rad=0.0, first_index=0) -> np.ndarray:
    """Reference for every stage, shape (n_stages, K+1).

    Stage i is device first_index + i of its array and is phase-shifted by (first_index + i) phase_step_rad.
    """
    if kind == "half_sine":
        one = half_sine(grid, amplitude_um)
        r = np.repeat(one[None, :], n_stages, axis=0)
    elif kind == "offset_sine":
        r = np.stack([offset_sine(grid, offset_um, amplitude_um, frequency_hz, (first_index + i) * phase_step_rad)
                      for i in range(n_stages)])
    elif kind == "csv":
        one = from_csv(grid, csv_path)
        r = np.repeat(one[None, :], n_stages, axis=0)
    else:
        raise ReferenceError(f"unknown reference kind {kind!r} (half_sine, offset_sine, csv)")
    if not np.all(np.isfinite(r)):
        raise ReferenceError("reference has non-finite values")
    return r
