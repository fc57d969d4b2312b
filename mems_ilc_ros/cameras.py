"""Many cameras: an array of devices split into camera groups, each group a graph of its own.

A group is one camera and the devices it sees: devices [first, first + n) of the array, given to
every node of the group by the shared parameters `first_stage_index` and `n_stages` (device i of
the group draws its errors and its reference phase from array index first + i, so the devices are
the same ones as in a run with every device on one camera) and the camera's frame layout
(`width_px` x `height_px`, the smallest of FRAME_SIZES that holds the group's devices). Each group's
estimator, ILC and stage shard run for its devices only, so a group needs nothing of another and the
groups run side by side:

- mode "processes": each group's graph in one process (its nodes in-process), all on this host;
- mode "hosts":     each group's camera_node and estimator_node on a camera host of its own, its
                    stage_node, ilc_node, recorder and driver on one control host (netns test hosts),
                    one process per node.

Groups are told apart by ROS domain (domain_base + g): on one network, equal topic names would
otherwise meet. merge() puts the groups' summaries together device by device.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from .arrays import with_shared
from .core.params import from_schema
from .core.vision import CameraParams, VisionError, array_layout

FRAME_SIZES = ((1280, 1024), (2560, 2048), (5120, 4096))
GROUP_WAIT_S = 120.0  # ilc_node's wait_timeout_s in a group run (a trial's data, the stage's report);
#                      estimator_node's trial_timeout_s half that: frames late under load are not lost


def frame_for(n_devices: int, camera_params: dict) -> tuple[int, int]:
    """The smallest of FRAME_SIZES whose layout holds n_devices (ValueError if none does)."""
    for w, h in FRAME_SIZES:
        try:
            array_layout(n_devices, from_schema(CameraParams, dict(camera_params, width_px=w, height_px=h)))
            return w, h
        except VisionError:
            continue
    raise ValueError(f"{n_devices} devices fit none of the frames {FRAME_SIZES}")


def one_camera(params: dict) -> dict:
    """params with one camera for every device, its frame the smallest that holds them."""
    w, h = frame_for(params["camera_node"]["n_stages"], params["camera_node"])
    out = {node: dict(v) for node, v in params.items()}
    out["camera_node"].update(width_px=w, height_px=h)
    return out


def split(params: dict, cameras: int) -> list[dict]:
    """The parameters of each camera group: equal device ranges in order, each with its frame."""
    n, first = params["ilc_node"]["n_stages"], params["ilc_node"]["first_stage_index"]
    if cameras < 1 or n % cameras:
        raise ValueError(f"{n} devices do not split into {cameras} equal camera groups")
    per = n // cameras
    return [one_camera(with_shared(params, n_stages=per, first_stage_index=first + g * per))
            for g in range(cameras)]


def merge(summaries: list[dict]) -> dict:
    """The groups' summaries as one: per trial, the devices of group 0, then group 1, ..."""
    trials = []
    for rows in zip(*(s["trials"] for s in summaries), strict=True):
        if len({r["trial"] for r in rows}) != 1:
            raise ValueError(f"the groups' trials differ: {[r['trial'] for r in rows]}")
        trials.append({"trial": rows[0]["trial"], "stages": [st for r in rows for st in _stages(r)],
                       "attempts": max(r["attempts"] for r in rows)})
    return {"trials": trials}


def _stages(trial: dict) -> list[dict]:
    return trial["stages"] if "stages" in trial else [trial]


def max_device_difference(a: dict, b: dict, keys=("rms_10hz_um", "rms_100hz_um", "max_abs_100hz_um",
                                                    "rms_estimator_um", "beta")) -> float:
    """Largest |a - b| over trials, devices and figures of two summaries of the same devices."""
    worst = 0.0
    for ta, tb in zip(a["trials"], b["trials"], strict=True):
        for sa, sb in zip(_stages(ta), _stages(tb), strict=True):
            for k in keys:
                if sa.get(k) is not None or sb.get(k) is not None:
                    worst = max(worst, abs(sa[k] - sb[k]))
    return worst


def compare(params: dict, n_cameras: int, seeds, run=None) -> dict:
    """Each seed: the array on n_cameras camera groups (merged) and on one camera, noise as params
    have it; final figures per seed and device, as arrays.compare gives them (for
    arrays.agreement_table: "array" the groups, "single" the one camera). run: a summary of a params
    dict (default the core runner, which gives the graph's figures to 1e-9)."""
    from .arrays import per_stage
    if run is None:
        from .core.runner import run_core

        def run(p):
            return run_core(p, progress=lambda _line: None)
    n = params["ilc_node"]["n_stages"]
    out = {"n": n, "seeds": list(seeds), "array": [], "single": []}
    for seed in seeds:
        p = with_shared(params, seed=seed)
        groups = merge([run(g) for g in split(p, n_cameras)])
        one = run(one_camera(p))
        out["array"].append([per_stage(groups, i)[-1] for i in range(n)])
        out["single"].append([per_stage(one, i)[-1] for i in range(n)])
    return out


# ---- the groups side by side

def _group_cmd(params: dict, out: str, domain: int, how: str) -> list[str]:
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "group_params.json")
    with open(path, "w") as fh:
        json.dump(params, fh)
    return [sys.executable, "-m", "mems_ilc_ros.cameras", how, path, out, str(domain)]


def run_groups(params: dict, cameras: int, mode: str, out: str, domain_base: int, record: bool = True,
               timeout_s: float = 1800.0) -> dict:
    """The array's camera groups side by side (mode 'processes' or 'hosts'); the merged summary, each
    group's, and the wall time from the first start to the last end."""
    from . import netns
    if mode not in ("processes", "hosts"):
        raise ValueError(f"mode {mode!r}: 'processes' or 'hosts'")
    groups = split(params, cameras)
    for g in groups:
        g["trial_recorder"]["record"] = record
        # groups side by side share the cores: a trial may take far longer than its sim time
        g["ilc_node"]["wait_timeout_s"] = max(g["ilc_node"]["wait_timeout_s"], GROUP_WAIT_S)
        g["estimator_node"]["trial_timeout_s"] = max(g["estimator_node"]["trial_timeout_s"], GROUP_WAIT_S / 2)
    net = None
    if mode == "hosts":
        net = netns.TestNet(("ctl",) + tuple(f"cam{g}" for g in range(cameras))).open()
    procs, logs = [], []
    t0 = time.monotonic()
    try:
        for g, p in enumerate(groups):
            cmd = _group_cmd(p, os.path.join(out, f"group{g}"), domain_base + g,
                             "group" if net is None else "group-hosts")
            if net is not None:
                cmd += [net.tag, f"cam{g}"]
            logs.append(open(os.path.join(out, f"group{g}", "group.log"), "w"))
            procs.append(subprocess.Popen(cmd, stdout=logs[-1], stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))
        codes = [p.wait(timeout=timeout_s) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        for fh in logs:
            fh.close()
        if net is not None:
            net.close()
    wall = time.monotonic() - t0
    bad = [g for g, c in enumerate(codes) if c != 0]
    if bad:
        raise RuntimeError(f"camera group(s) {bad} failed (see {out}/group*/group.log)")
    summaries = []
    for g in range(cameras):
        with open(os.path.join(out, f"group{g}", "summary.json")) as fh:
            summaries.append(json.load(fh))
    return {"merged": merge(summaries), "groups": summaries, "wall_s": wall}


def _group_main(argv) -> int:
    """python -m mems_ilc_ros.cameras group PARAMS.json OUT DOMAIN [NET_TAG HOST]: one group's run."""
    how, path, out, domain = argv[0], argv[1], argv[2], int(argv[3])
    with open(path) as fh:
        params = json.load(fh)
    if how == "group":
        from .graph import run_graph
        summary = run_graph(params, run_dir=out, domain_id=domain)
    else:
        from . import netns
        from .multihost import run_on_hosts
        tag, cam = argv[4], argv[5]
        net = netns.TestNet.attached(tag, ("ctl", cam))
        layout = {"ctl": ("driver", "stage_node", "ilc_node") +
                  (("trial_recorder",) if params["trial_recorder"]["record"] else ()),
                  cam: ("camera_node", "estimator_node")}
        summary = run_on_hosts(params, net, layout, run_dir=out, domain_id=domain)
    summary["bag_messages"] = _bag_messages(os.path.join(out, "bag")) if params["trial_recorder"]["record"] else None
    with open(os.path.join(out, "summary.json"), "w") as fh:
        json.dump(summary, fh)
    return 0


def _bag_messages(path: str) -> int:
    """Messages in the group's bag (every topic but frames, statuses and diagnostics)."""
    from pathlib import Path

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        return sum(c.msgcount for c in reader.connections)


if __name__ == "__main__":
    sys.exit(_group_main(sys.argv[1:]))
