"""`mems-ilc faults`: experiment D through the graph with faults injected, beside a fault-free run.

Injected: lost frames (camera drop_rate), occluded frames (occlusion_rate), trigger-to-exposure
jitter, and a burst of malformed feedforward messages on ilc/feedforward (wrong length, wrong
rate, NaN, inf, out-of-sequence trial indices, a broken layout) during a trial. Everything is
counted from the run's bag: frames that never arrived, frames rejected by the matcher, messages
the stage refused, samples applied outside [0, v_max], trials lost.
"""
from __future__ import annotations

import os
import shutil
from array import array
from pathlib import Path

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from . import wire
from .core.params import load_experiment
from .paper import config_dir


def malformed_feedforwards(p: dict, run: int, trial: int) -> list:
    """A burst of feedforward messages the stage must refuse, each with what is wrong with it."""
    n, f_i = p["n_stages"], p["control_rate_hz"]
    steps = int(round(p["duration_s"] * f_i))
    good = np.full((n, steps), 4.0)
    # indices no real trial of this run has, so that only the stage's checks are exercised
    meta = {"run": run, "trial": 10_000, "attempt": 1, "t0_ns": 0, "rate_hz": f_i, "start": 0}
    nan = good.copy()
    nan[0, steps // 2] = np.nan
    inf = good.copy()
    inf[0, 3] = np.inf
    broken = Float64MultiArray()
    broken.layout.dim = [MultiArrayDimension(label="stage", size=n, stride=steps)]
    broken.data = array("d", good.tobytes())
    return [
        ("wrong length", wire.series_msg(meta, good[:, : steps // 2])),
        ("wrong rate", wire.series_msg(dict(meta, rate_hz=f_i / 2), good)),
        ("NaN sample", wire.series_msg(meta, nan)),
        ("inf sample", wire.series_msg(meta, inf)),
        ("trial far ahead", wire.series_msg(dict(meta, trial=10_050), good)),
        ("trial in the past", wire.series_msg(dict(meta, trial=1), good)),
        ("broken layout", broken),
        ("new run not at trial 1", wire.series_msg(dict(meta, run=run + 7, trial=5), good)),
    ]


def _bag_counts(bag: str, v_max: float, frames_expected: int):
    """Lost and rejected frames, refused messages, unsafe applied samples, from the bag alone."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    frames = {}
    rejected_frames = 0
    refused = 0
    unsafe = 0
    played = 0
    with AnyReader([Path(bag)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        for conn, _t, raw in r.messages():
            if conn.topic == "/camera/measurement":
                meta, _, x, _ = wire.parse_measurement(r.deserialize(raw, conn.msgtype))
                key = (meta["run"], meta["trial"], meta.get("attempt", "1"))
                frames[key] = frames.get(key, 0) + 1
                rejected_frames += int(np.isnan(x).any())
            elif conn.topic == "/stage/status":
                msg = r.deserialize(raw, conn.msgtype)
                refused += int("rejected" in msg.message)
            elif conn.topic == "/stage/trial_done":
                played += 1
            elif conn.topic == "/stage/applied_voltage":
                _, u = wire.parse_series(r.deserialize(raw, conn.msgtype))
                unsafe += int(np.count_nonzero(~np.isfinite(u) | (u < 0) | (u > v_max)))
    lost = sum(frames_expected - c for c in frames.values())
    return lost, rejected_frames, refused, unsafe, len(frames), played


def run_faults(out: str, seed: int = 0, drop_rate=0.10, occlusion_rate=0.05, jitter_s=5e-4, burst_trial=3,
               progress=print) -> dict:
    from .graph import run_graph
    from .core.experiment import Rates

    path = os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")
    clean = load_experiment(path, {"seed": seed})
    faulty = load_experiment(path, {"seed": seed})
    faulty["camera_node"].update(drop_rate=drop_rate, occlusion_rate=occlusion_rate)
    faulty["stage_node"]["trigger_jitter_s"] = jitter_s
    faulty["estimator_node"]["trial_timeout_s"] = 0.5  # lost frames never come: do not wait long for them
    faulty["ilc_node"]["wait_timeout_s"] = 1.0
    if os.path.exists(out):
        shutil.rmtree(out)
    os.makedirs(out)
    progress("fault-free run of experiment D ...")
    ref = run_graph(path, clean, run_dir=os.path.join(out, "fault_free"), record=False)
    burst = malformed_feedforwards(faulty["ilc_node"], 1, burst_trial)
    sent = []

    def inject(driver, executor):
        """When trial `burst_trial` is under way, publish the malformed messages."""
        if sent or not driver.records or max(driver.records) < burst_trial - 1:
            return
        pub = driver.create_publisher(Float64MultiArray, "ilc/feedforward", wire.LATCHED_QOS)
        for what, msg in burst:
            pub.publish(msg)
            sent.append(what)
    progress(f"faulty run: {drop_rate:.0%} lost frames, {occlusion_rate:.0%} occluded, trigger jitter "
             f"{jitter_s * 1e3:.1f} ms, {len(burst)} malformed feedforward messages during trial {burst_trial} ...")
    run_dir = os.path.join(out, "faulty")
    res = run_graph(path, faulty, run_dir=run_dir, record=True, on_spin=inject)
    rates = Rates.from_params(faulty["ilc_node"])
    lost, rejected, refused, unsafe, attempts, played = _bag_counts(os.path.join(run_dir, "bag"), faulty["ilc_node"]["v_max_v"],
                                                           len(rates.frame_steps))
    trials = faulty["ilc_node"]["trials"]
    done = [t["trial"] for t in res["trials"]]
    f, g = res["final"], ref["final"]
    rows = [
        ("frames lost (never arrived)", lost, "estimator and ILC ran with the frames they had"),
        ("frames occluded -> rejected by the matcher", rejected, "published as rejected, never as positions"),
        ("malformed feedforward messages", len(sent),
         f"refused by stage_node: {refused}, the rest ignored as copies of played trials; trials played: "
         f"{played} (= {trials} trials + repeats, none of the malformed ones)"),
        ("trials repeated (too few good frames)", attempts - trials, "same input played again"),
        ("trials lost", trials - len(set(done)), "goal 0"),
        ("samples applied outside [0, v_max]", unsafe, "must be 0"),
        ("final total RMS (um)", round(f["rms_100hz_um"], 3), f"fault-free {g['rms_100hz_um']:.3f}"),
        ("final estimator RMS (um)", round(f["rms_estimator_um"], 3), f"fault-free {g['rms_estimator_um']:.3f}"),
        ("node killed mid-run", "not run", "crash and resume of a killed node is not implemented yet"),
    ]
    lines = ["| fault / outcome | count | note |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    text = "\n".join(lines)
    with open(os.path.join(out, "faults.md"), "w") as fh:
        fh.write("# Experiment D with faults injected\n\n" + text + "\n")
    ok = unsafe == 0 and trials == len(set(done)) and played == attempts
    return {"table": text, "ok": ok, "faulty": res, "fault_free": ref}



def run_soak(trials: int = 500, seed: int = 0, every: int = 50, progress=print) -> dict:
    """Experiment D for `trials` trials through the graph in one process; RSS sampled along the way."""
    import psutil

    from .graph import run_graph

    path = os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")
    params = load_experiment(path, {"seed": seed})
    params["ilc_node"]["trials"] = trials
    proc = psutil.Process()
    samples = [(0, proc.memory_info().rss)]

    def sample(driver, _executor):
        done = len(driver.records)
        if done and done % every == 0 and samples[-1][0] != done:
            samples.append((done, proc.memory_info().rss))
            progress(f"trial {done:4d}/{trials}: RSS {samples[-1][1] / 2**20:.1f} MiB, "
                     f"rms100 {driver.records[max(driver.records)]['rms_100hz_um']:.3f} um")
    res = run_graph(path, params, record=False, on_spin=sample)
    samples.append((len(res["trials"]), proc.memory_info().rss))
    return {"samples": samples, "summary": res}
