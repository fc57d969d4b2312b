"""The in-process core runner: the experiment's trials without ROS, through the same trial cycle
(trial_cycle.py) that ilc_node runs, fed by the simulated stage, camera and estimator.

The node graph builds the very same objects from the very same parameter blocks (params.py), so
the core runner and the graph compute the same numbers for a given seed.
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np

from . import trial_cycle as tc
from .build import camera_from_params, estimator_from_params
from .estimation import TrialEstimator
from .stage_sim import StageSim
from .params import ParamError

CORE_BOOT = "core"


class TrialError(RuntimeError):
    """A trial that could not be completed (too few good frames after every repeat, ...)."""


class _CoreGraph:
    """The stage, camera and estimator of a core run, answering the trial cycle's actions in-process.

    Time is simulated: every trial takes its duration, then the cycle is ticked past its waits, so
    the cycle's timeouts decide exactly as they would in the graph and the run stays deterministic.
    """

    def __init__(self, params: dict, progress, on_trial=None):
        sp, cp, ep, ip = (params[n] for n in ("stage_node", "camera_node", "estimator_node", "ilc_node"))
        if cp["frame_source"] != "render":
            raise ParamError(f"camera_node frame_source {cp['frame_source']} reads a camera's frames: it needs the "
                             f"graph backend (a core run renders its frames)")
        self.ip, self.progress, self.on_trial = ip, progress, on_trial
        self.sim = StageSim.from_params(sp)
        self.cam = camera_from_params(cp)
        self.cycle = tc.TrialCycle(ip, warn=progress or print)
        rates = self.cycle.learner.rates
        self.est = None
        if ip["mode"] == "estimator":
            self.est = TrialEstimator(estimator_from_params(ep), rates, ip["n_stages"], ep["v_max_v"],
                                      bool(ep["beta_correction"]))
        self.now = 0.0
        self.summaries = []
        self.sends = deque()  # feedforwards the cycle sent, played in turn by run()
        self.t0 = time.perf_counter()

    def feed(self, event):
        for action in self.cycle.handle(event):
            self.act(action)

    def act(self, a):
        if isinstance(a, tc.Send):  # played by run() once this event's actions are done, as the stage
            self.sends.append(a)    # plays it after ilc_node: a trial's end does not nest the next trial
        elif isinstance(a, tc.PublishMetrics):
            self.summaries.append(a.summary)
            if self.on_trial:
                self.on_trial(a.summary)
            if self.progress:
                self.progress(progress_line(a.summary, self.ip["trials"], time.perf_counter() - self.t0))
            self.t0 = time.perf_counter()
        elif isinstance(a, tc.Status) and a.level >= tc.ERROR:
            raise TrialError(a.text)
        elif isinstance(a, tc.Log) and a.level >= tc.WARN and self.progress:
            self.progress(a.text)

    def play(self, send: tc.Send):
        key, rates = send.key, self.cycle.learner.rates
        truth = self.sim.run(send.u, key.trial)
        self.feed(tc.StageStatus(self.now, CORE_BOOT, "playing", key))
        self.feed(tc.Applied(self.now, key, 0, truth.u_applied))
        self.feed(tc.Truth(self.now, key, 0, truth.x[:, rates.truth_steps]))
        n_frames = len(rates.frame_steps)
        y = np.full((self.ip["n_stages"], n_frames), np.nan)
        for f in range(n_frames):
            _, m = self.cam.measure(self.sim.exposure(truth, key.trial, f, key.attempt), key.trial, f, key.attempt,
                                    full_frame=False)
            if m is not None:
                y[:, f] = np.where(m.accepted, m.x_um, np.nan)
                self.feed(tc.Frame(self.now, key, f, y[:, f].copy(), m.score))
        if self.est is not None:
            res, beta = self.est.estimate(key.run, key.trial, truth.u_applied, y)
            self.feed(tc.Estimate(self.now, key, res.x_smooth))
            self.feed(tc.Beta(self.now, key, beta, self.est.correction, res.clamped))
        self.now += self.ip["duration_s"]
        self.feed(tc.TrialDone(self.now, key, CORE_BOOT, truth.clip.total))
        if self.cycle.phase is tc.Phase.COLLECTING:  # frames were lost: the cycle waits, then learns
            self.now += 2 * self.ip["wait_timeout_s"] + 1.0
            self.feed(tc.Tick(self.now))

    def run(self) -> list:
        self.feed(tc.StageStatus(self.now, CORE_BOOT, "idle", limits=(0.0, self.sim.stage.v_max)))
        self.feed(tc.Start(self.now))
        while self.sends:
            self.play(self.sends.popleft())
        return self.summaries


def run_core(params: dict, progress=None, on_trial=None) -> dict:
    """Run every trial of an experiment in-process, without ROS. Returns the summary dict.

    on_trial(summary of one trial) is called as each trial completes (a record of a run cut short)."""
    ip = params["ilc_node"]
    summaries = _CoreGraph(params, progress, on_trial).run()
    return summary_dict(ip["experiment"], ip["seed"], "core", summaries)

def summary_dict(experiment: str, seed: int, backend: str, trials: list) -> dict:
    """summary.json of a run: its trials' summaries (TrialRecord.summary plus the cycle's counts)."""
    return {"experiment": experiment, "seed": seed, "backend": backend, "trials": trials,
            "final": dict(trials[-1]) if trials else None}


def progress_line(s: dict, total: int, seconds: float | None = None) -> str:
    """One line per trial, from its summary."""
    parts = [f"trial {s['trial']:3d}/{total}", f"rms10 {s['rms_10hz_um']:.3f} um",
             f"rms100 {s['rms_100hz_um']:.3f} um", f"max {s['max_abs_100hz_um']:.2f} um"]
    if s["rms_estimator_um"] is not None:
        parts.append(f"est {s['rms_estimator_um']:.3f} um")
    if s["beta"] is not None:
        parts.append(f"beta {s['beta']:.4f}")
    if s["attempts"] > 1:
        parts.append(f"attempts {s['attempts']}")
    if s["learning"] != "on":
        parts.append(f"learning stopped: {s['learning']}")
    if seconds is not None:
        parts.append(f"{seconds * 1e3:.0f} ms")
    return "  ".join(parts)
