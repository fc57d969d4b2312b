"""The simulated stage as a driver (stage_driver.StageDriver): core/stage_sim.StageSim behind the
interface, with both optional capabilities (the true position, the exposure positions)."""
from __future__ import annotations

import numpy as np

from .core.stage_sim import StageSim
from .stage_driver import EXPOSURE, TRUTH, Readback, StageDriver


class SimDriver(StageDriver):
    """The true stage of eq. 1-4 with its hidden errors; a trial is computed whole when written."""

    capabilities = frozenset({TRUTH, EXPOSURE})

    def __init__(self, params: dict):
        super().__init__(params)
        self.sim = None
        self._truth = None   # TrialTruth of the trial last written
        self._key = None     # (trial, attempt) of it

    def on_configure(self):
        self.sim = StageSim.from_params(self.p)

    def on_cleanup(self):
        self.sim = self._truth = None

    on_shutdown = on_cleanup

    def params_changed(self, params: dict):
        super().params_changed(params)
        if self.sim is not None:
            self.sim = StageSim.from_params(self.p)

    def write(self, trial: int, attempt: int, u: np.ndarray):
        self._truth, self._key = self.sim.run(u, trial), (trial, attempt)

    def read(self, k0: int, k1: int) -> Readback:
        frames = self.sim.rates.frame_steps  # sorted: the triggers in [k0, k1) without a scan of the trial
        lo, hi = (int(i) for i in np.searchsorted(frames, (k0, k1)))
        return Readback(self._truth.u_applied[:, k0:k1], [(f, int(frames[f])) for f in range(lo, hi)])

    def output_zero(self) -> np.ndarray:
        self._truth = None
        return np.zeros(self.p["n_stages"])

    def truth(self, steps: np.ndarray) -> np.ndarray:
        return self._truth.x[:, steps]

    def exposure(self, frame: int) -> np.ndarray:
        trial, attempt = self._key
        return self.sim.exposure(self._truth, trial, frame, attempt)
