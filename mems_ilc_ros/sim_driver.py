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
        # the true stage's filter (core/plant.simulate_first_order) is imported when the device opens,
        # so that the first trial written does not wait for the import (a cold import under load takes
        # seconds, and a trial's clock runs from the feedforward's send)
        import scipy.signal  # noqa: F401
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
        frames = self.sim.rates.frame_steps
        return Readback(self._truth.u_applied[:, k0:k1],
                        [(f, int(k)) for f, k in enumerate(frames) if k0 <= k < k1])

    def output_zero(self) -> np.ndarray:
        self._truth = None
        return np.zeros(self.p["n_stages"])

    def truth(self, steps: np.ndarray) -> np.ndarray:
        return self._truth.x[:, steps]

    def exposure(self, frame: int) -> np.ndarray:
        trial, attempt = self._key
        return self.sim.exposure(self._truth, trial, frame, attempt)
