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

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from . import wire
from .core.params import load_experiment
from .paper import config_dir


def malformed_feedforwards(p: dict, run: int, trial: int, key: bytes | None = None) -> list:
    """A burst of feedforward messages the stage must refuse, each with what is wrong with it. With the
    run's key they carry its tag, so that the stage's own checks of their content are exercised (a
    faulty ILC of the run, not a peer: a peer's untagged ones are `make attack`'s)."""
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
        ("wrong length", wire.series_msg(meta, good[:, : steps // 2], key=key)),
        ("wrong rate", wire.series_msg(dict(meta, rate_hz=f_i / 2), good, key=key)),
        ("NaN sample", wire.series_msg(meta, nan, key=key)),
        ("inf sample", wire.series_msg(meta, inf, key=key)),
        ("trial far ahead", wire.series_msg(dict(meta, trial=10_050), good, key=key)),
        ("trial in the past", wire.series_msg(dict(meta, trial=1), good, key=key)),
        ("broken layout", broken),
        ("new run not at trial 1", wire.series_msg(dict(meta, run=run + 7, trial=5), good, key=key)),
    ]


def _bag_counts(bag, frames_expected: int, v_max: float):
    """Lost and rejected frames and unsafe applied samples of the bag's run (bag.read_bag)."""
    attempts = [td.buffer for td in bag.trials.values() if td.buffer.frames_received]
    lost = sum(frames_expected - b.frames_received for b in attempts)
    rejected = sum(b.rejected_frames() for b in attempts)
    unsafe = sum(td.buffer.unsafe_applied(v_max) for td in bag.trials.values())
    return lost, rejected, unsafe


def _kill_hook(node, after_trial, down_s, events, progress):
    """An on_spin hook: SIGKILL `node` while the stage plays trial after_trial + 1, restart it down_s later."""
    import time

    def chaos(handle):
        done = len(handle.driver.records)
        message, values = handle.driver.stage_state
        playing = message == "playing" and values.get("trial") == str(after_trial + 1)
        if not events and done >= after_trial and playing:
            # "mid-trial" when the stage said "playing" moments ago (a trial lasts longer than that)
            fresh = time.monotonic() - handle.driver.stage_state_at < 0.1
            handle.kill(node)
            events.append(("killed", node, after_trial + 1, time.monotonic(), fresh))
            progress(f"SIGKILL {node} during trial {after_trial + 1}")
        elif len(events) == 1 and time.monotonic() - events[0][3] > down_s:
            handle.restart(node)
            events.append(("restarted", node, len(handle.driver.records), time.monotonic()))
            progress(f"restarted {node}")
    return chaos


def _resilient(params: dict, out: str):
    """Timeouts for a run with faults: lost frames never come, a restarted process takes seconds."""
    params["estimator_node"]["trial_timeout_s"] = 0.5
    params["ilc_node"]["wait_timeout_s"] = 5.0
    params["ilc_node"]["max_repeats"] = 10
    params["ilc_node"]["state_file"] = os.path.abspath(os.path.join(out, "ilc_state.json"))
    return params


def run_faults(out: str, seed: int = 0, drop_rate=0.10, occlusion_rate=0.05, jitter_s=5e-4, burst_trial=3,
               kill="ilc_node", kill_after=7, kill_each=False, progress=print, on_run_done=None) -> dict:
    """Experiment D, one process per node, with every fault at once; beside a fault-free run."""
    from .graph import run_graph

    path = os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")
    if os.path.exists(out):
        shutil.rmtree(out)
    os.makedirs(out)
    clean = load_experiment(path, {"seed": seed})
    run_dir = os.path.join(out, "faulty")
    os.makedirs(run_dir)
    faulty = _resilient(load_experiment(path, {"seed": seed}), run_dir)
    faulty["camera_node"].update(drop_rate=drop_rate, occlusion_rate=occlusion_rate)
    faulty["stage_node"]["trigger_jitter_s"] = jitter_s
    # the kill falls inside a trial: ticks of tick_s, as at real time (with fast_tick_s a process-per-node run
    # plays a trial in a few tens of ms, and the kill hook once missed it)
    faulty["stage_node"]["fast_tick_s"] = 0.0
    progress("fault-free run of experiment D ...")
    ref = run_graph(clean, run_dir=os.path.join(out, "fault_free"), record=False)
    done = on_run_done or (lambda _name: None)
    done("fault-free run")
    sent, events = [], []
    chaos = _kill_hook(kill, kill_after, 1.0, events, progress) if kill else None

    def inject(handle):
        driver = handle.driver
        if not sent and driver.records and max(driver.records) >= burst_trial - 1:
            pub = driver.create_publisher(Float64MultiArray, "ilc/feedforward", wire.LATCHED_QOS)
            for what, msg in malformed_feedforwards(faulty["ilc_node"], 1, burst_trial, driver.key):
                pub.publish(msg)  # during trial `burst_trial`
                sent.append(what)
        if chaos:
            chaos(handle)
    progress(f"faulty run (one process per node): {drop_rate:.0%} lost frames, {occlusion_rate:.0%} occluded, "
             f"trigger jitter {jitter_s * 1e3:.1f} ms, 8 malformed feedforward messages during trial "
             f"{burst_trial}, {kill or 'no node'} killed during trial {kill_after + 1} ...")
    res = run_graph(faulty, processes=True, run_dir=run_dir, record=True, on_spin=inject)
    done("faulty run")
    rows, once, unsafe = _faulty_rows(faulty, run_dir, res, ref, sent, kill, kill_after, events)
    kills = _kill_rows(out, seed, faulty["ilc_node"]["trials"], progress, done) if kill_each else []
    rows += [row for row, _ok in kills]
    lines = ["| fault / outcome | count | note |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    text = "\n".join(lines)
    with open(os.path.join(out, "faults.md"), "w") as fh:
        fh.write("# Experiment D with faults injected\n\n" + text + "\n")
    ok = unsafe == 0 and once and all(ok_k for _row, ok_k in kills) and len(events) == (2 if kill else 0)
    return {"table": text, "ok": ok, "faulty": res, "fault_free": ref, "events": events}


def _faulty_rows(faulty, run_dir, res, ref, sent, kill, kill_after, events):
    """The faulty run's rows, counted from its bag alone (and the refusals from the stage's counters)."""
    from .bag import read_bag, summary_from_bag
    from .core.rates import Rates
    rates = Rates.from_params(faulty["ilc_node"])
    bag = read_bag(os.path.join(run_dir, "bag"))
    lost, rejected, unsafe = _bag_counts(bag, len(rates.frame_steps), faulty["ilc_node"]["v_max_v"])
    refused = sum(v for k, v in res.get("refused", {}).items() if k.startswith("stage_"))
    bag_trials = [t["trial"] for t in summary_from_bag(bag)["trials"]]
    trials = faulty["ilc_node"]["trials"]
    done = [t["trial"] for t in res["trials"]]
    once = done == bag_trials == list(range(1, trials + 1))
    f, g = res["final"], ref["final"]
    rows = [
        ("frames lost (never arrived)", lost, "estimator and ILC ran with the frames they had"),
        ("frames occluded -> rejected by the matcher", rejected, "published as rejected, never as positions"),
        ("malformed feedforward messages", len(sent),
         f"refused by stage_node (its counters): {refused}, the rest ignored as copies of played trials"),
        ("node killed (SIGKILL) and restarted", kill or "none",
         f"during trial {kill_after + 1}; " + ", ".join(f"{e[0]} {e[1]}" for e in events)),
        ("trial attempts played beyond one per trial", bag.played - trials,
         "re-runs of a trial cut short or with too few good frames, same input"),
        ("trials lost", trials - len(set(done)), f"goal 0; every trial once in summary.json and in the bag: {once}"),
        ("samples applied outside [0, v_max]", unsafe, "must be 0"),
        ("final total RMS (um)", round(f["rms_100hz_um"], 3), f"fault-free {g['rms_100hz_um']:.3f}"),
        ("final estimator RMS (um)", round(f["rms_estimator_um"], 3), f"fault-free {g['rms_estimator_um']:.3f}"),
    ]
    return rows, once, unsafe


def _kill_rows(out, seed, trials, progress, done):
    """Each node killed and restarted in a run of its own: [(row, every trial once)]."""
    rows = []
    for node in ("stage_node", "camera_node", "estimator_node", "ilc_node", "trial_recorder"):
        progress(f"kill run: {node} ...")
        kr = run_kill(os.path.join(out, f"kill_{node}"), node, seed=seed, progress=progress)
        done(f"{node} kill run")
        ok_k = kr["bag_trials"] == [t["trial"] for t in kr["summary"]["trials"]] == list(range(1, trials + 1))
        rerun = [j for j, a in kr["attempts"].items() if a > 1]
        count = f"{len(set(kr['bag_trials']))}/{trials}" + ("" if ok_k else " LOST")
        rows.append(((f"{node} killed and restarted (no other fault)", count,
                      f"re-run: trials {rerun}; final total RMS {kr['summary']['final']['rms_100hz_um']:.3f} um"),
                     ok_k))
    return rows


def run_soak(trials: int = 500, seed: int = 0, every: int = 50, progress=print, on_trial=None) -> dict:
    """Experiment D for `trials` trials through the graph in one process; RSS sampled along the way."""
    import psutil

    from .graph import run_graph

    path = os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")
    params = load_experiment(path, {"seed": seed})
    params["ilc_node"]["trials"] = trials
    proc = psutil.Process()
    samples = [(0, proc.memory_info().rss)]

    def sample(handle):
        driver = handle.driver
        done = len(driver.records)
        if on_trial and done:
            on_trial(driver.records[max(driver.records)])
        if done and done % every == 0 and samples[-1][0] != done:
            samples.append((done, proc.memory_info().rss))
            progress(f"trial {done:4d}/{trials}: RSS {samples[-1][1] / 2**20:.1f} MiB, "
                     f"rms100 {driver.records[max(driver.records)]['rms_100hz_um']:.3f} um")
    res = run_graph(params, record=False, on_spin=sample)
    samples.append((len(res["trials"]), proc.memory_info().rss))
    return {"samples": samples, "summary": res}


def run_kill(out: str, node: str, seed: int = 0, after_trial: int = 5, down_s: float = 1.0, progress=print,
             stage_rtf: float = 2.0) -> dict:
    """Experiment D with one node per process; SIGKILL `node` during trial after_trial + 1 and restart it.

    ilc_node keeps its state in RUN/ilc_state.json and resumes from it; a restarted trial_recorder
    takes over the bag the kill left unfinished; a trial the kill cut short (or the recorder lost)
    is re-run as a new attempt. Returns the summary, the bag's completed trials and the attempts.
    """
    from .graph import run_graph
    from .bag import read_bag, summary_from_bag

    path = os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")
    if os.path.exists(out):
        shutil.rmtree(out)
    os.makedirs(out)
    params = _resilient(load_experiment(path, {"seed": seed}), out)
    params["stage_node"]["real_time_factor"] = stage_rtf  # a trial lasts long enough to be cut in the middle
    events = []
    res = run_graph(params, processes=True, run_dir=out, record=True,
                    on_spin=_kill_hook(node, after_trial, down_s, events, progress))
    bag = read_bag(os.path.join(out, "bag"))
    from_bag = summary_from_bag(bag)
    attempts = {td.trial: td.attempt for td in bag.completed}
    return {"summary": res, "bag_trials": [t["trial"] for t in from_bag["trials"]], "attempts": attempts,
            "events": [e[:3] for e in events], "from_bag": from_bag,
            "mid_trial": bool(events and events[0][4])}
