"""A run's bag read back: every trial's messages filed into their trial, and the run rescored from
them with the same code as the live run (core/learner.TrialRecord.summary), so the bag alone
gives summary.json's figures."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import wire
from .core.assembly import TrialBuffer
from .core.learner import METRIC_KEYS, TrialRecord
from .core.metrics import trial_metrics
from .core.rates import Rates


@dataclass
class TrialData:
    trial: int
    attempt: int
    buffer: TrialBuffer
    estimate: np.ndarray | None = None
    beta: np.ndarray | None = None
    beta_correction: bool = False
    completed: bool = False


@dataclass
class BagRun:
    experiment: str
    mode: str
    run: int
    rates: Rates
    reference: np.ndarray            # (n, K+1) um
    trials: dict = field(default_factory=dict)   # (trial, attempt) -> TrialData
    counts: dict = field(default_factory=dict)   # topic -> messages in the bag (all runs)
    malformed: int = 0                           # recorded messages that belong to no trial
    played: int = 0                              # trial attempts the stage reported done (stage/trial_done)
    refused: int = 0                             # feedforward refusals the stage reported (stage/status refused)

    @property
    def completed(self):
        """The attempt that completed each trial, in trial order: the last attempt with ilc/metrics
        (an earlier one has metrics too when a restarted recorder lost part of it and it was re-run)."""
        last = {}
        for td in self.trials.values():
            if td.completed and (td.trial not in last or td.attempt > last[td.trial].attempt):
                last[td.trial] = td
        return [last[j] for j in sorted(last)]


def read_bag(path: str) -> BagRun:
    """The last run recorded in the bag at path (a rosbag2 directory)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    msgs = []
    counts = {}
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _t, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic in ("/clock", "/estimator/status", "/ilc/status", "/sim/exposure",
                              "/stage/camera_trigger", "/camera/image_raw"):
                continue
            msgs.append((conn.topic, reader.deserialize(raw, conn.msgtype)))
    refs = [(wire.parse_series(m, wire.UM)) for t, m in msgs if t == "/ilc/reference"]
    if not refs:
        raise ValueError(f"{path}: no /ilc/reference in the bag (was the run recorded from its start?)")
    meta, ref = refs[-1]
    run = int(meta["run"])
    f_i = float(meta["rate_hz"])
    rates = Rates.from_params({"control_rate_hz": f_i, "duration_s": (ref.shape[1] - 1) / f_i,
                               "camera_rate_hz": float(meta["camera_rate_hz"]),
                               "ground_truth_rate_hz": float(meta["truth_rate_hz"])})
    out = BagRun(meta.get("experiment", "-"), meta.get("mode", "?"), run, rates, ref, counts=counts)
    n = ref.shape[0]

    def trial_of(m) -> TrialData | None:
        if int(m.get("run", -1)) != run:
            return None
        key = wire.trial_key(m)[1:]
        if key not in out.trials:
            out.trials[key] = TrialData(key[0], key[1], TrialBuffer(n, rates))
        return out.trials[key]

    for topic, m in msgs:
        if topic == "/stage/status":
            out.refused += int(bool(wire.status_values(m).get("refused")))
            continue
        out.played += int(topic == "/stage/trial_done")
        try:
            _take(out, topic, m, trial_of)
        except (wire.WireError, ValueError, KeyError):
            out.malformed += 1  # recorded as it was sent (say, a malformed feedforward): not part of a trial
    for topic, m in msgs:
        if topic == "/ilc/metrics":
            values = wire.status_values(m)
            key = (int(values["trial"]), int(values.get("attempts", 1)))
            if int(values.get("run", -1)) == run and key in out.trials:
                out.trials[key].completed = True
    return out


def _take(out: BagRun, topic: str, m, trial_of):
    """File one recorded message into its trial (metrics are read afterwards: bag order is receipt order)."""
    if topic not in ("/camera/measurement", "/stage/ground_truth", "/stage/applied_voltage", "/estimator/estimate",
                     "/estimator/beta"):
        return  # the other topics name no trial's data (metrics are read afterwards)
    if topic == "/camera/measurement":
        meta, _t, x, score = wire.parse_measurement(m)
        td = trial_of(meta)
        if td:
            td.buffer.add_frame(int(meta["frame"]), x, score)
        return
    meta, x = wire.parse_series(m)
    td = trial_of(meta)
    if td is None:
        return
    if topic == "/stage/ground_truth":
        td.buffer.add_truth(int(meta["start"]), x / wire.UM)
    elif topic == "/stage/applied_voltage":
        td.buffer.add_applied(int(meta["start"]), x)
    elif topic == "/estimator/estimate":
        td.estimate = x / wire.UM
    elif topic == "/estimator/beta":
        td.beta, td.beta_correction = x[:, 0], meta.get("correction") == "1"


def summary_from_bag(run: BagRun) -> dict:
    """summary.json's trials (their scores and beta), recomputed from the bag."""
    trials = []
    for td in run.completed:
        x_est = td.estimate if run.mode == "estimator" else None
        per = trial_metrics(run.reference, td.buffer.truth, td.buffer.frames, run.rates.n_per_frame,
                            run.rates.n_per_truth, x_est)
        beta = td.beta if (x_est is not None and td.beta_correction) else None
        full = TrialRecord(td.trial, per, beta, 0, td.attempt).summary()  # the live run's summary
        trials.append({k: full[k] for k in ("trial", *METRIC_KEYS, "beta", "stages") if k in full})
    return {"experiment": run.experiment, "run": run.run, "trials": trials,
            "final": dict(trials[-1]) if trials else None}
