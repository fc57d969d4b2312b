"""What stage_node runs: the interlock, the true stage (eq. 1-4 with its hidden errors), the trigger
instants and the tip's positions over each exposure."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import from_schema
from .plant import InputError, TrialTruth, TrueStage, TrueStageParams, exposure_times
from .rates import Rates
from .rng import stream


def refusal(u: np.ndarray, v_max: float, interlock_policy: str) -> str | None:
    """Why the interlock refuses the whole input u, or None: non-finite samples always, samples outside
    [0, v_max] with policy reject (policy clip clips them instead)."""
    bad = int(np.count_nonzero(~np.isfinite(u)))
    if bad:
        return f"{bad} non-finite samples: trial refused"
    if interlock_policy == "reject":
        out = int(np.count_nonzero((u < 0) | (u > v_max)))
        if out:
            return f"{out} samples outside [0, {v_max}] V: trial refused (interlock_policy reject)"
    return None


@dataclass
class StageSim:
    """What stage_node runs: the true stage, the trigger instants and the exposure positions."""

    rates: Rates
    stage: TrueStage
    exposure_s: float
    exposure_samples: int
    trigger_jitter_s: float = 0.0
    seed: int = 0
    interlock_policy: str = "clip"

    @classmethod
    def from_params(cls, p: dict):
        rates = Rates.from_params(p)
        tp = from_schema(TrueStageParams, p)
        stage = TrueStage(rates.grid.dt, tp, p["n_stages"], p["seed"], p["v_max_v"], p["first_stage_index"])
        return cls(rates, stage, p["exposure_s"], p["exposure_samples"], p["trigger_jitter_s"], p["seed"],
                   p["interlock_policy"])

    def run(self, u, trial: int) -> TrialTruth:
        """The interlock first: with policy reject, any sample outside [0, v_max] refuses the trial."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        reason = refusal(u, self.stage.v_max, self.interlock_policy)
        if reason:
            raise InputError(reason)
        return self.stage.run(u, trial)

    def exposure(self, truth: TrialTruth, trial: int, frame: int, attempt: int = 1) -> np.ndarray:
        """(n, M) positions over the exposure of frame `frame` (um); the exposure may start late (jitter)."""
        t = self.rates.frame_steps[frame] * self.rates.grid.dt
        if self.trigger_jitter_s > 0:
            key = (trial, frame) if attempt == 1 else (trial, frame, attempt)
            t += abs(stream(self.seed, "trigger-jitter", *key).standard_normal()) * self.trigger_jitter_s
        return self.stage.position_at(truth, exposure_times(t, self.exposure_s, self.exposure_samples), trial)
