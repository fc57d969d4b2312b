"""What estimator_node runs for each trial, and run_core with it: the estimator of eq. 6-21 with beta
carried from trial to trial (beta_1 = 1; trial j starts from the beta trial j-1 ended with), over the
frames the ILC also uses (implausible ones screened out the same way, trial_cycle.screen_frames)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .estimator import EstimateResult, Estimator
from .rates import Rates, frames_to_samples
from .trial_cycle import screen_frames


@dataclass
class TrialEstimator:
    estimator: Estimator
    rates: Rates
    n_stages: int
    v_max: float
    correction: bool
    history: dict = field(default_factory=dict)   # run -> {trial: (beta, slope, acc) after it}

    def estimate(self, run: int, trial: int, u: np.ndarray, frames: np.ndarray,
                 prior: np.ndarray | None = None) -> tuple[EstimateResult, np.ndarray]:
        """(result, beta after the trial). prior: the beta trial j-1 ended with, as the ILC last saw it
        (used when this estimator has no history of the run, e.g. after a restart)."""
        runs = self.history.setdefault(run, {})
        prev = runs.get(trial - 1)
        if prev is None:
            start = np.ones(self.n_stages) if trial == 1 or prior is None else np.asarray(prior, dtype=float)
            prev = (start, None, None)
        beta_prev, slope_prev, acc_prev = prev
        y = screen_frames(frames, self.v_max, self.estimator.model, self.rates.n_per_frame * self.rates.grid.dt)
        res = self.estimator.run(u, frames_to_samples(y, self.rates), beta_prev, slope_prev, acc_prev)
        beta = res.beta if self.correction else beta_prev
        runs[trial] = (beta, res.beta_slope, res.acc) if self.correction else (beta, None, None)
        return res, beta
