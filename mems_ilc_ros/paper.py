"""The paper's experiments A-D, their published figures, and the comparison table."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PaperExperiment:
    key: str
    config: str
    figures: tuple  # (summary field, label, paper value)


EXPERIMENTS = (
    PaperExperiment("A", "paper_a_halfsine_10hz.yaml",
                    (("rms_10hz_um", "RMS at 10 Hz", 0.40), ("rms_100hz_um", "RMS at 100 Hz", 0.79))),
    PaperExperiment("B", "paper_b_sine4hz_10hz.yaml",
                    (("rms_10hz_um", "RMS at 10 Hz", 1.3), ("rms_100hz_um", "RMS at 100 Hz", 6.4),
                     ("max_abs_100hz_um", "max abs error at 100 Hz", 13.8))),
    PaperExperiment("C", "paper_c_sine4hz_kf.yaml",
                    (("rms_100hz_um", "total RMS", 0.658), ("rms_estimator_um", "estimator RMS", 0.620))),
    PaperExperiment("D", "paper_d_sine4hz_kf_beta.yaml",
                    (("rms_100hz_um", "total RMS", 0.252), ("rms_estimator_um", "estimator RMS", 0.176))),
)

# Beyond the paper: experiment D with a better model correction and designed ILC laws.
BEYOND = (
    PaperExperiment("D+q", "beyond_d_sine4hz_kf_qilc.yaml", ("scalar beta", "Q-filtered P-type")),
    PaperExperiment("D+no", "beyond_d_sine4hz_kf_noilc.yaml", ("scalar beta", "norm-optimal")),
    PaperExperiment("D+beta(u)", "beyond_d_sine4hz_kf_betau.yaml", ("beta(u)", "P-type")),
    PaperExperiment("D+beta(u)+no", "beyond_d_sine4hz_kf_betau_noilc.yaml", ("beta(u)", "norm-optimal")),
)
# Beyond the paper: arrays of stages in one camera frame, each device with its own errors and reference phase.
ARRAYS = (
    PaperExperiment("4x D", "array_d_4stages_beta.yaml", ("scalar beta", "P-type (paper)")),
    PaperExperiment("4x D+beta(u)+no", "array_d_4stages_betau_noilc.yaml", ("beta(u)", "norm-optimal")),
    PaperExperiment("16x D+beta(u)+no", "array_d_16stages_betau_noilc.yaml", ("beta(u)", "norm-optimal")),
)
# Another device: D's method on device B (pole 60 rad/s, static map 0.9 h(u) (1 + 0.03 (u - 4.5))), with the
# paper's model and with the model identified from the device's own 10 Hz frames (mems-ilc identify); trial 1
# from 0 V (D's) or from the model's dynamic inverse of eq. 1 (first_input: model_inverse), D's device beside.
# figures: (device, model, trial 1's input)
DEVICES = (
    PaperExperiment("D model start", "beyond_d_sine4hz_kf_beta_model_start.yaml",
                    ("paper's", "paper's eq. 1-2", "model inverse")),
    PaperExperiment("B-dev paper model", "device_b_d_sine4hz_kf_beta.yaml", ("B", "paper's eq. 1-2", "0 V")),
    PaperExperiment("B-dev identified", "device_b_d_sine4hz_kf_beta_identified.yaml",
                    ("B", "identified (config/models/device_b.yaml)", "0 V")),
    PaperExperiment("B-dev paper model, model start", "device_b_d_sine4hz_kf_beta_model_start.yaml",
                    ("B", "paper's eq. 1-2", "model inverse")),
    PaperExperiment("B-dev identified, model start", "device_b_d_sine4hz_kf_beta_identified_model_start.yaml",
                    ("B", "identified (config/models/device_b.yaml)", "model inverse")),
)
GOALS = {"rms_100hz_um": 0.12, "rms_estimator_um": 0.08}  # for beta(u): total and estimator RMS


def trials_to_final(summary: dict, within: float = 0.10, last: int = 5) -> int:
    """First trial whose total RMS is within `within` of the final level: the mean of the last `last`
    trials (one final trial alone is as noisy as any other; its mean over the converged trials is not)."""
    rms = [t["rms_100hz_um"] for t in summary["trials"]]
    level = float(np.mean(rms[-last:]))
    for t, r in zip(summary["trials"], rms):
        if r <= (1 + within) * level:
            return t["trial"]
    return summary["trials"][-1]["trial"]


TOLERANCE = 0.35  # each figure within +-35 % of the paper's


def config_dir() -> str:
    """config/experiments of the source tree, or of the installed package's share directory."""
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "config", "experiments")
    if os.path.isdir(here):
        return here
    try:
        from ament_index_python.packages import get_package_share_directory
        return os.path.join(get_package_share_directory("mems_ilc_ros"), "config", "experiments")
    except Exception:  # noqa: BLE001 - no ament index: only the source tree can help
        raise FileNotFoundError("config/experiments not found in the source tree or the ament index") from None


def _beyond_rows(results: dict) -> list:
    """The beyond-the-paper rows, on experiment D's stage and seeds."""
    lines = []
    rows = [e for e in ((EXPERIMENTS[3],) + BEYOND) if e.key in results]
    if any(e.key != "D" for e in rows):
        lines += ["", "Beyond the paper, on experiment D's stage and seeds (paper, D: total 0.252 um, estimator "
                  "0.176 um; goals for beta(u): total <= 0.12 um, estimator <= 0.08 um):", "",
                  "| exp | gain correction | ILC | total RMS (um) | estimator RMS (um) | trials to within 10 % of "
                  "the final level | total RMS per seed (um) |", "|---|---|---|---|---|---|---|"]
        for exp in rows:
            runs = results[exp.key]
            tot = np.array([r["final"]["rms_100hz_um"] for r in runs])
            est = np.array([r["final"]["rms_estimator_um"] for r in runs])
            to10 = np.mean([trials_to_final(r) for r in runs])
            model, law = ("scalar beta", "P-type (paper)") if exp.key == "D" else exp.figures
            lines.append(f"| {exp.key} | {model} | {law} | {tot.mean():.3f} | {est.mean():.3f} | {to10:.1f} | "
                         + " / ".join(f"{v:.3f}" for v in tot) + " |")
    return lines


def _array_rows(results: dict) -> list:
    """The arrays' rows: figures per device, over the devices and seeds."""
    lines = []
    arrays = [e for e in ARRAYS if e.key in results]
    if arrays:
        lines += ["", "Arrays of stages in one 1280x1024 frame (devices with their own gain, shape error, wear and "
                  "reference phase; figures per device, over the devices and seeds):", "",
                  "| exp | devices | gain correction | ILC | total RMS, mean (um) | worst device, mean over seeds "
                  "(um) | estimator RMS, mean (um) | trials to within 10 % of the final level |",
                  "|---|---|---|---|---|---|---|---|"]
        for exp in arrays:
            runs = results[exp.key]
            per = np.array([[st["rms_100hz_um"] for st in r["final"]["stages"]] for r in runs])  # (seeds, n)
            est = np.array([[st["rms_estimator_um"] for st in r["final"]["stages"]] for r in runs])
            to10 = np.mean([trials_to_final(r) for r in runs])
            model, law = exp.figures
            lines.append(f"| {exp.key} | {per.shape[1]} | {model} | {law} | {per.mean():.3f} | "
                         f"{per.mean(axis=0).max():.3f} | {est.mean():.3f} | {to10:.1f} |")
    return lines


def _device_rows(results: dict) -> list:
    """Another device with D's method: its rows with the paper's and the identified model, D's beside."""
    lines = []
    devices = [e for e in DEVICES if e.key in results]
    if devices:
        lines += ["", "Another device, D's method (scalar beta, P-type): device B, true pole 60 rad/s and static map "
                  "0.9 h(u) (1 + 0.03 (u - 4.5)), wear and contact spread as D's (D on the paper's device: "
                  "total 0.252 um in the paper):", "",
                  "| exp | device | model | trial 1's input | total RMS (um) | estimator RMS (um) | final beta | "
                  "total RMS per seed (um) |", "|---|---|---|---|---|---|---|---|"]
        rows = [(e.key, e.figures) for e in devices]
        if "D" in results:
            rows.insert(0, ("D", ("paper's", "paper's eq. 1-2", "0 V")))
        for key, (device, model, start) in rows:
            runs = results[key]
            tot = np.array([r["final"]["rms_100hz_um"] for r in runs])
            est = np.array([r["final"]["rms_estimator_um"] for r in runs])
            beta = np.array([r["final"]["beta"] for r in runs])
            lines.append(f"| {key} | {device} | {model} | {start} | {tot.mean():.3f} | {est.mean():.3f} | "
                         f"{beta.mean():.4f} | " + " / ".join(f"{v:.3f}" for v in tot) + " |")
    return lines


def table(results: dict, seeds: list) -> tuple[str, bool]:
    """Markdown table of this project's figures beside the paper's.

    results: {key: [summary per seed]}. Returns (markdown, all figures within tolerance).
    """
    lines = ["| exp | figure | paper (um) | this project, mean (um) | ratio | within +-35 % | per seed (um) |",
             "|---|---|---|---|---|---|---|"]
    all_ok = True
    for exp in EXPERIMENTS:
        if exp.key not in results:
            continue
        finals = [s["final"] for s in results[exp.key]]
        for field, label, paper in exp.figures:
            vals = np.array([f[field] for f in finals], dtype=float)
            mean = float(vals.mean())
            ratio = mean / paper
            ok = abs(ratio - 1) <= TOLERANCE
            all_ok &= ok
            per = " / ".join(f"{v:.3f}" for v in vals)
            lines.append(f"| {exp.key} | {label} | {paper:.3f} | {mean:.3f} | {ratio:.2f} | "
                         f"{'yes' if ok else 'NO'} | {per} |")
    if "C" in results and "D" in results:
        c = np.mean([s["final"]["rms_estimator_um"] for s in results["C"]])
        d = np.mean([s["final"]["rms_estimator_um"] for s in results["D"]])
        gain = 1 - d / c
        ok = gain >= 0.5
        all_ok &= ok
        lines.append(f"| C->D | estimator RMS reduction by beta | 72 % | {100 * gain:.0f} % | | "
                     f"{'yes' if ok else 'NO'} (goal >= 50 %) | |")
    lines += _beyond_rows(results) + _array_rows(results) + _device_rows(results)
    lines.append("")
    lines.append(f"Seeds: {', '.join(map(str, seeds))}. Scored samples: metrics.py (k = 0 is never scored). "
                 "Final level: the mean total RMS of the last 5 trials.")
    return "\n".join(lines), all_ok
