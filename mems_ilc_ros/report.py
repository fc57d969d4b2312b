"""`mems-ilc report DIR`: the paper's figures and a table, regenerated from the run's bag alone.

Everything here is read back from DIR/bag (rosbags' AnyReader): the reference, the ground truth,
the frames, the estimates and beta; the per-trial figures are recomputed with the same metrics as
the live run (core/metrics.py), so they equal summary.json.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from .bag import BagRun, read_bag, summary_from_bag


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


@dataclass
class _Figures:
    """The last trial of one stage, and where its figures go."""

    run: BagRun
    summary: dict
    out: str
    stage: int
    written: list = field(default_factory=list)

    def __post_init__(self):
        run, rates, stage = self.run, self.run.rates, self.stage
        last = run.completed[-1]
        self.t, self.rates = rates.grid.t, rates
        self.tt, self.tf = self.t[rates.truth_steps], self.t[rates.frame_steps]
        self.r = run.reference[stage]
        self.x = last.buffer.truth[stage, rates.truth_steps]
        self.y = last.buffer.frames[stage]
        self.est = last.estimate[stage] if last.estimate is not None and run.mode == "estimator" else None
        self.n = run.reference.shape[0]
        self.rows = self.summary["trials"]
        self.name = f"{run.experiment}, trial {last.trial}" + (f", device {stage} of {self.n}" if self.n > 1 else "")

    def save(self, fig, fname):
        path = os.path.join(self.out, fname)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        _plt().close(fig)
        self.written.append(path)

    def tracking(self, plt):
        """Fig. 5 / 8 / 10 / 11: reference and output."""
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(self.t, self.r, "k-", lw=1, label="reference")
        ax.plot(self.tt, self.x, "-", color="tab:blue", lw=1.2, label="stage (ground truth, 100 Hz)")
        ax.plot(self.tf, self.y, "o", color="tab:red", ms=4, label="camera (10 Hz)")
        if self.est is not None:
            ax.plot(self.t, self.est, "--", color="tab:green", lw=1, label="estimate x(k|kf)")
        ax.set(xlabel="time (s)", ylabel="position (um)", title=f"Reference and output: {self.name}")
        ax.legend(loc="best", fontsize=8)
        self.save(fig, "tracking.png")

    def error(self, plt):
        """Fig. 9 / 12 / 13: error at 10 Hz and at 100 Hz (and the estimator's)."""
        rates, tt, tf = self.rates, self.tt, self.tf
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(tt[1:], (self.r[rates.truth_steps] - self.x)[1:], "-", color="tab:blue", lw=1, label="r - x at 100 Hz")
        ax.plot(tf[1:], (self.r[rates.frame_steps] - self.y)[1:], "o-", color="tab:red", ms=3, lw=0.8,
                label="r - y at 10 Hz")
        if self.est is not None:
            ax.plot(tt[1:], (self.est[rates.truth_steps] - self.x)[1:], "-", color="tab:green", lw=1,
                    label="estimator error")
        ax.axhline(0, color="k", lw=0.5)
        ax.set(xlabel="time (s)", ylabel="error (um)", title=f"Error: {self.name} (k = 0 not scored)")
        ax.legend(loc="best", fontsize=8)
        self.save(fig, "error.png")

    def rms_per_trial(self, plt):
        """Fig. 6: RMS error against trial."""
        rows = self.rows
        j = [row["trial"] for row in rows]
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.semilogy(j, [row["rms_10hz_um"] for row in rows], "o-", label="RMS at 10 Hz (camera)")
        ax.semilogy(j, [row["rms_100hz_um"] for row in rows], "s-", label="RMS at 100 Hz (ground truth)")
        if rows[0]["rms_estimator_um"] is not None:
            ax.semilogy(j, [row["rms_estimator_um"] for row in rows], "^-", label="estimator RMS")
        ax.set(xlabel="trial", ylabel="RMS error (um)", title=f"RMS error per trial: {self.run.experiment}"
               + (f" (mean of {self.n} devices)" if self.n > 1 else ""))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        self.save(fig, "rms_per_trial.png")

    def estimate(self, plt):
        """The estimate against measurement and truth, zoomed on 0.6 s to show the intersample behaviour."""
        t, tt, tf = self.t, self.tt, self.tf
        fig, ax = plt.subplots(figsize=(8, 4))
        z, zt, zf = (v <= min(0.6, t[-1]) for v in (t, tt, tf))
        ax.plot(t[z], self.est[z], "-", color="tab:green", lw=1.2, label="estimate x(k|kf), 1 kHz")
        ax.plot(tt[zt], self.x[zt], ".", color="tab:blue", ms=5, label="ground truth, 100 Hz")
        ax.plot(tf[zf], self.y[zf], "o", color="tab:red", ms=6, mfc="none", label="camera, 10 Hz")
        ax.set(xlabel="time (s)", ylabel="position (um)", title=f"Estimate, measurement and truth: {self.name}")
        ax.legend(fontsize=8)
        self.save(fig, "estimate.png")

    def beta(self, plt):
        """beta per trial (eq. 21)."""
        rows = self.rows
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot([row["trial"] for row in rows], [row["beta"] for row in rows], "o-")
        ax.set(xlabel="trial", ylabel="beta", title=f"Gain correction beta (eq. 21): {self.run.experiment}")
        ax.grid(True, alpha=0.3)
        self.save(fig, "beta.png")


def figures(run: BagRun, summary: dict, out: str, stage: int = 0) -> list:
    """PNG figures like the paper's, for one stage. Returns the written paths."""
    plt = _plt()
    os.makedirs(out, exist_ok=True)
    f = _Figures(run, summary, out, stage)
    f.tracking(plt)
    f.error(plt)
    f.rms_per_trial(plt)
    if f.n > 1:
        f.written += array_figures(run, summary, out)
    if f.est is not None:
        f.estimate(plt)
    if f.rows[0]["beta"] is not None:
        f.beta(plt)
    return f.written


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
