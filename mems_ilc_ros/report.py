"""`mems-ilc report DIR`: the paper's figures and a table, regenerated from the run's bag alone.

Everything here is read back from DIR/bag (rosbags' AnyReader): the reference, the ground truth,
the frames, the estimates and beta; the per-trial figures are recomputed with the same metrics as
the live run (core/metrics.py), so they equal summary.json.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import wire
from .core.assembly import TrialBuffer
from .core.rates import Rates
from .core.metrics import trial_metrics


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
    if topic in ("/stage/trial_done", "/ilc/metrics", "/ilc/reference"):
        return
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
    """summary.json's trials, recomputed from the bag."""
    trials = []
    for td in run.completed:
        x_est = td.estimate if run.mode == "estimator" else None
        per = trial_metrics(run.reference, td.buffer.truth, td.buffer.frames, run.rates.n_per_frame,
                            run.rates.n_per_truth, x_est)
        row = {"trial": td.trial}
        for key in per[0]:
            vals = [m[key] for m in per]
            row[key] = None if vals[0] is None else float(np.mean(vals))
        beta = td.beta if (x_est is not None and td.beta_correction) else None
        row["beta"] = None if beta is None else float(np.mean(beta))
        if len(per) > 1:
            row["stages"] = [dict(m, beta=None if beta is None else float(beta[i])) for i, m in enumerate(per)]
        trials.append(row)
    return {"experiment": run.experiment, "run": run.run, "trials": trials,
            "final": dict(trials[-1]) if trials else None}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def figures(run: BagRun, summary: dict, out: str, stage: int = 0) -> list:
    """PNG figures like the paper's, for one stage. Returns the written paths."""
    plt = _plt()
    os.makedirs(out, exist_ok=True)
    written = []
    last = run.completed[-1]
    rates = run.rates
    t = rates.grid.t
    tt = t[rates.truth_steps]
    tf = t[rates.frame_steps]
    r = run.reference[stage]
    x = last.buffer.truth[stage, rates.truth_steps]
    y = last.buffer.frames[stage]
    est = last.estimate[stage] if last.estimate is not None and run.mode == "estimator" else None
    n = run.reference.shape[0]
    name = f"{run.experiment}, trial {last.trial}" + (f", device {stage} of {n}" if n > 1 else "")

    def save(fig, fname):
        path = os.path.join(out, fname)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    # Fig. 5 / 8 / 10 / 11: reference and output
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, r, "k-", lw=1, label="reference")
    ax.plot(tt, x, "-", color="tab:blue", lw=1.2, label="stage (ground truth, 100 Hz)")
    ax.plot(tf, y, "o", color="tab:red", ms=4, label="camera (10 Hz)")
    if est is not None:
        ax.plot(t, est, "--", color="tab:green", lw=1, label="estimate x(k|kf)")
    ax.set(xlabel="time (s)", ylabel="position (um)", title=f"Reference and output: {name}")
    ax.legend(loc="best", fontsize=8)
    save(fig, "tracking.png")

    # Fig. 9 / 12 / 13: error at 10 Hz and at 100 Hz (and the estimator's)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(tt[1:], (r[rates.truth_steps] - x)[1:], "-", color="tab:blue", lw=1, label="r - x at 100 Hz")
    ax.plot(tf[1:], (r[rates.frame_steps] - y)[1:], "o-", color="tab:red", ms=3, lw=0.8, label="r - y at 10 Hz")
    if est is not None:
        ax.plot(tt[1:], (est[rates.truth_steps] - x)[1:], "-", color="tab:green", lw=1, label="estimator error")
    ax.axhline(0, color="k", lw=0.5)
    ax.set(xlabel="time (s)", ylabel="error (um)", title=f"Error: {name} (k = 0 not scored)")
    ax.legend(loc="best", fontsize=8)
    save(fig, "error.png")

    # Fig. 6: RMS error against trial
    rows = summary["trials"]
    j = [row["trial"] for row in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(j, [row["rms_10hz_um"] for row in rows], "o-", label="RMS at 10 Hz (camera)")
    ax.semilogy(j, [row["rms_100hz_um"] for row in rows], "s-", label="RMS at 100 Hz (ground truth)")
    if rows[0]["rms_estimator_um"] is not None:
        ax.semilogy(j, [row["rms_estimator_um"] for row in rows], "^-", label="estimator RMS")
    ax.set(xlabel="trial", ylabel="RMS error (um)",
           title=f"RMS error per trial: {run.experiment}" + (f" (mean of {n} devices)" if n > 1 else ""))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, "rms_per_trial.png")
    if n > 1:
        written += array_figures(run, summary, out)

    # estimate against measurement and truth, zoomed on 0.5 s to show the intersample behaviour
    if est is not None:
        fig, ax = plt.subplots(figsize=(8, 4))
        z = t <= min(0.6, t[-1])
        ax.plot(t[z], est[z], "-", color="tab:green", lw=1.2, label="estimate x(k|kf), 1 kHz")
        zt = tt <= min(0.6, t[-1])
        ax.plot(tt[zt], x[zt], ".", color="tab:blue", ms=5, label="ground truth, 100 Hz")
        zf = tf <= min(0.6, t[-1])
        ax.plot(tf[zf], y[zf], "o", color="tab:red", ms=6, mfc="none", label="camera, 10 Hz")
        ax.set(xlabel="time (s)", ylabel="position (um)", title=f"Estimate, measurement and truth: {name}")
        ax.legend(fontsize=8)
        save(fig, "estimate.png")
    # beta per trial
    if rows[0]["beta"] is not None:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(j, [row["beta"] for row in rows], "o-")
        ax.set(xlabel="trial", ylabel="beta", title=f"Gain correction beta (eq. 21): {run.experiment}")
        ax.grid(True, alpha=0.3)
        save(fig, "beta.png")
    return written


def array_figures(run: BagRun, summary: dict, out: str, most: int = 16) -> list:
    """An array: the last trial's error of every device (up to `most`), and each device's RMS per trial."""
    plt = _plt()
    last = run.completed[-1]
    rates = run.rates
    tt = rates.grid.t[rates.truth_steps]
    n = run.reference.shape[0]
    shown = min(n, most)
    cols = min(4, shown)
    rows = -(-shown // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.2 * rows), sharex=True, sharey=True, squeeze=False)
    err = run.reference[:, rates.truth_steps] - last.buffer.truth[:, rates.truth_steps]
    for i, ax in enumerate(axes.flat):
        if i >= shown:
            ax.axis("off")
            continue
        ax.plot(tt[1:], err[i, 1:], "-", color="tab:blue", lw=0.8)
        ax.axhline(0, color="k", lw=0.4)
        ax.set_title(f"device {i}", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("r - x (um)", fontsize=8)
    fig.suptitle(f"Error at 100 Hz, every device: {run.experiment}, trial {last.trial}"
                 + (f" (first {shown} of {n})" if shown < n else ""), fontsize=10)
    fig.tight_layout()
    paths = [os.path.join(out, "array_error.png")]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    j = [row["trial"] for row in summary["trials"]]
    for i in range(n):
        ax.semilogy(j, [row["stages"][i]["rms_100hz_um"] for row in summary["trials"]], "-", lw=0.8,
                    label=f"device {i}" if n <= 8 else None)
    ax.set(xlabel="trial", ylabel="total RMS (um)", title=f"RMS error per trial, each of {n} devices")
    ax.grid(True, which="both", alpha=0.3)
    if n <= 8:
        ax.legend(fontsize=7)
    fig.tight_layout()
    paths.append(os.path.join(out, "array_rms_per_trial.png"))
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


def table(summary: dict) -> str:
    lines = [f"# {summary['experiment']}: trials read back from the bag", "",
             "| trial | RMS 10 Hz (um) | RMS 100 Hz (um) | max abs 100 Hz (um) | estimator RMS (um) | beta |",
             "|---|---|---|---|---|---|"]

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)
    for row in summary["trials"]:
        lines.append(f"| {row['trial']} | {fmt(row['rms_10hz_um'], '.3f')} | {fmt(row['rms_100hz_um'], '.3f')} | "
                     f"{fmt(row['max_abs_100hz_um'], '.2f')} | {fmt(row['rms_estimator_um'], '.3f')} | "
                     f"{fmt(row['beta'], '.4f')} |")
    final = summary["trials"][-1]
    if "stages" in final:
        lines += ["", f"Last trial ({final['trial']}), each device:", "",
                  "| device | RMS 10 Hz (um) | RMS 100 Hz (um) | max abs 100 Hz (um) | estimator RMS (um) | beta |",
                  "|---|---|---|---|---|---|"]
        for i, st in enumerate(final["stages"]):
            lines.append(f"| {i} | {fmt(st['rms_10hz_um'], '.3f')} | {fmt(st['rms_100hz_um'], '.3f')} | "
                         f"{fmt(st['max_abs_100hz_um'], '.2f')} | {fmt(st['rms_estimator_um'], '.3f')} | "
                         f"{fmt(st['beta'], '.4f')} |")
    return "\n".join(lines) + "\n"


def report(run_dir: str) -> dict:
    """Figures and table.md into run_dir/report from run_dir/bag; returns the recomputed summary."""
    run = read_bag(os.path.join(run_dir, "bag"))
    summary = summary_from_bag(run)
    if not summary["trials"]:
        raise ValueError(f"{run_dir}/bag holds no completed trial")
    out = os.path.join(run_dir, "report")
    figures(run, summary, out)
    with open(os.path.join(out, "table.md"), "w") as fh:
        fh.write(table(summary))
    return summary


def paper_figure(results: dict, path: str):
    """Bars of this project's figures (mean and range over seeds) beside the paper's, A-D."""
    from .paper import EXPERIMENTS
    plt = _plt()
    labels, paper, ours, lo, hi = [], [], [], [], []
    for exp in EXPERIMENTS:
        if exp.key not in results:
            continue
        for fld, label, value in exp.figures:
            vals = np.array([s["final"][fld] for s in results[exp.key]], dtype=float)
            labels.append(f"{exp.key}: {label}")
            paper.append(value)
            ours.append(vals.mean())
            lo.append(vals.mean() - vals.min())
            hi.append(vals.max() - vals.mean())
    xs = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ax.bar(xs - 0.2, paper, 0.4, label="paper", color="0.6")
    ax.bar(xs + 0.2, ours, 0.4, yerr=[lo, hi], capsize=3, label="mems_ilc_ros (mean, range over seeds)",
           color="tab:blue")
    ax.set_yscale("log")
    ax.set_xticks(xs, labels, rotation=30, ha="right", fontsize=8)
    ax.set(ylabel="um", title="Experiments A-D: this project beside the paper")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
