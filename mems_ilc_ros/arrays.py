"""Arrays of stages against the same stages run alone.

Device i of an array draws its gain, shape and wear errors, its contact scatter and its
reference phase from its array index (core/plant.py, core/references.py), so a one-stage run
with `first_stage_index: i` is that device on its own. With the pixel noise and the scene
jitter off the two runs see the same frames around each tip and must give the same numbers;
with noise on they agree within the noise. They agree closely: a seed gives the same scene
jitter (common to every tip of a frame) in both runs; what differs is the pixel noise around
each tip (device 0's patch noise is drawn first in both frames, so device 0 differs least).
"""
from __future__ import annotations

import numpy as np

from .core.learner import METRIC_KEYS

from .core.runner import run_core

NOISE_OFF = {"camera_node": {"jitter_um": 0.0, "read_noise_dn": 0.0, "shot_noise_gain": 0.0,
                             "drop_rate": 0.0, "occlusion_rate": 0.0},
             "stage_node": {"trigger_jitter_s": 0.0}}


def with_values(params: dict, values: dict) -> dict:
    """A copy of params with {node: {key: value}} set (shared keys go to every node)."""
    out = {node: dict(v) for node, v in params.items()}
    for node, kv in values.items():
        out[node].update(kv)
    return out


def with_shared(params: dict, **shared) -> dict:
    return with_values(params, {node: shared for node in params})


def noise_off(params: dict) -> dict:
    return with_values(params, NOISE_OFF)


def single_stage(params: dict, i: int) -> dict:
    """The parameters of device i of the array in params, run on its own."""
    first = params["ilc_node"]["first_stage_index"]
    return with_shared(params, n_stages=1, first_stage_index=first + i)


def per_stage(summary: dict, i: int) -> list[dict]:
    """Device i's figures per trial (METRIC_KEYS and beta); a one-stage summary holds them at the top."""
    keys = METRIC_KEYS + ("beta",)
    return [{k: (t["stages"][i] if "stages" in t else t)[k] for k in keys} for t in summary["trials"]]


def max_difference(array_summary: dict, singles: list[dict]) -> float:
    """Largest |array - single| over devices, trials and figures (um; beta is dimensionless)."""
    worst = 0.0
    for i, single in enumerate(singles):
        for a, b in zip(per_stage(array_summary, i), per_stage(single, 0), strict=True):
            for k in a:
                if a[k] is not None or b[k] is not None:
                    worst = max(worst, abs(a[k] - b[k]))
    return worst


def compare(params: dict, seeds, run=run_core) -> dict:
    """Each seed: the array run and each device alone. Returns final figures per seed and device."""
    n = params["ilc_node"]["n_stages"]
    out = {"n": n, "seeds": list(seeds), "array": [], "single": []}
    for seed in seeds:
        p = with_shared(params, seed=seed)
        arr = run(p)
        out["array"].append([per_stage(arr, i)[-1] for i in range(n)])
        out["single"].append([per_stage(run(single_stage(p, i)), 0)[-1] for i in range(n)])
    return out


def agreement(cmp: dict, field: str = "rms_100hz_um") -> dict:
    """The rule of "within the noise", per device: the largest |array - single| over the seeds (worst)
    against the noise, the seed-to-seed std of the single run; the figures a, s are (seeds, n)."""
    a = np.array([[d[field] for d in row] for row in cmp["array"]])    # (seeds, n)
    s = np.array([[d[field] for d in row] for row in cmp["single"]])
    if len(cmp["seeds"]) < 2:
        raise ValueError("the noise (std over seeds) needs 2 or more seeds")
    worst, noise = np.abs(a - s).max(axis=0), s.std(axis=0, ddof=1)
    return {"a": a, "s": s, "worst": worst, "noise": noise, "within": worst <= noise}


def agreement_table(cmp: dict, field: str = "rms_100hz_um", labels=("in the array", "alone")) -> tuple[str, bool]:
    """Markdown: per device, the figure in the array and alone (mean and std over the seeds), the
    largest |array - alone| over the seeds, and the noise: the seed-to-seed std of the device run
    alone. They agree within the noise when the largest difference is below that std (agreement).
    labels: the two runs' names in the table (cmp["array"]'s, cmp["single"]'s)."""
    g = agreement(cmp, field)
    a, s = g["a"], g["s"]
    lines = [f"| device | {labels[0]}: mean +- std (um) | {labels[1]}: mean +- std (um) | largest difference (um) | "
             f"noise: std over seeds, {labels[1]} (um) | within the noise |", "|---|---|---|---|---|---|"]
    for i in range(cmp["n"]):
        lines.append(f"| {i} | {a[:, i].mean():.3f} +- {a[:, i].std(ddof=1):.3f} | "
                     f"{s[:, i].mean():.3f} +- {g['noise'][i]:.3f} | {g['worst'][i]:.4f} | {g['noise'][i]:.3f} | "
                     f"{'yes' if g['within'][i] else 'NO'} |")
    return "\n".join(lines), bool(g["within"].all())
