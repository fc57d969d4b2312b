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

# Beyond the paper: extra rows of the table, each beside the paper experiment it improves on.
BEYOND = (
    PaperExperiment("D+beta(u)", "beyond_d_sine4hz_kf_betau.yaml",
                    (("rms_100hz_um", "total RMS (goal <= 0.12)", 0.252),
                     ("rms_estimator_um", "estimator RMS (goal <= 0.08)", 0.176))),
)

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
    beyond = [e for e in BEYOND if e.key in results]
    if beyond:
        lines += ["", "Beyond the paper (compared with the paper's figure of the experiment it improves on):", "",
                  "| exp | figure | paper (um) | this project, mean (um) | ratio to paper | per seed (um) |",
                  "|---|---|---|---|---|---|"]
        for exp in beyond:
            finals = [s["final"] for s in results[exp.key]]
            for field, label, paper in exp.figures:
                vals = np.array([f[field] for f in finals], dtype=float)
                lines.append(f"| {exp.key} | {label} | {paper:.3f} | {vals.mean():.3f} | {vals.mean() / paper:.2f} | "
                             + " / ".join(f"{v:.3f}" for v in vals) + " |")
    lines.append("")
    lines.append(f"Seeds: {', '.join(map(str, seeds))}. Scored samples: metrics.py (k = 0 is never scored).")
    return "\n".join(lines), all_ok
