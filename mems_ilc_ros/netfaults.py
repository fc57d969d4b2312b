"""Experiment D over three test hosts with a bad network: a lossy, slow link, or a link cut mid-run.

run_lossy: host b's frames pass a forwarder that drops `loss` of them and delays the rest (netns.forward).
run_cut:   one host's link is down for cut_s seconds while the stage plays a trial in real time; the ILC
           reports the node it misses, plays the cut trial again once the link is back, and the bag
           holds every trial once.
"""
from __future__ import annotations

import os
import shutil
import time

from . import netns, wire
from .multihost import THREE_HOSTS, run_on_hosts

CUT_WAIT_S = 2.0      # the ILC's wait_timeout_s in a cut run: it gives up on a trial's data this soon
CUT_REPEATS = 20      # ... and plays it again this often at most (a 5-s cut needs a few)


def _fresh(out):
    if os.path.exists(out):
        shutil.rmtree(out)
    os.makedirs(out)
    return out


def bag_trials(bag_path: str) -> dict:
    """{trial: its attempt} of the bag's run, one per trial: the attempt that completed it (bag.BagRun.
    completed; an earlier attempt the recorder reported incomplete was played again and is not counted)."""
    from .bag import read_bag
    return {td.trial: td.attempt for td in read_bag(bag_path).completed}


def once_in_bag(result: dict) -> bool:
    """Every trial of the summary is in the bag once, by the very attempt the summary reports."""
    trials = result["summary"]["trials"]
    return result["bag"] == {t["trial"]: t["attempts"] for t in trials} and \
        [t["trial"] for t in trials] == list(range(1, len(trials) + 1))


def run_lossy(params: dict, out: str, loss=0.05, delay_s=0.020, jitter_s=0.005, seed=0) -> dict:
    """Experiment D on THREE_HOSTS with host b's link impaired; the summary, the forwarder's counts, wall time."""
    _fresh(out)
    t0 = time.monotonic()
    with netns.TestNet(tuple(THREE_HOSTS), impaired=("b",), loss=loss, delay_s=delay_s, jitter_s=jitter_s,
                       seed=seed) as net:
        summary = run_on_hosts(params, net, THREE_HOSTS, run_dir=out)
        counts = net.forwarder_counts("b")
    return {"summary": summary, "forwarded": counts, "wall_s": time.monotonic() - t0,
            "bag": bag_trials(os.path.join(out, "bag"))}


def cut_hook(net, report: dict, host: str, after_trial: int, cut_s: float, at: str = "playing",
             duration_s: float = 0.0):
    """An on_spin hook (run in the driver's process): once trial 1 is done, ilc_node's wait_timeout_s
    lowered to CUT_WAIT_S (trial 1 keeps the default: a stage that has just started waits for its
    readers first); host's link down once the stage plays trial after_trial + 1 (at="playing"), or
    END_LEAD_S before that trial of duration_s ends at real-time playback (at="end": its end, and
    so every estimate of it, is then still to come), up cut_s later.
    report gets the events and the ILC's repeats naming a missing node (ilc/status value `missing`)."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    if at not in CUT_AT:
        raise ValueError(f"cut at {at!r}: one of {', '.join(CUT_AT)}")
    events, missing = report.setdefault("events", []), report.setdefault("missing", [])
    state = {"sub": None, "set": None, "playing_at": None}

    def on_status(msg):
        v = wire.status_values(msg)
        if v.get("missing"):
            missing.append((int(v["trial"]), v["missing"]))

    def lowered(d) -> bool:
        if state["set"] is None and d.records:
            client = AsyncParameterClient(d, "ilc_node")
            state["set"] = client.set_parameters([Parameter("wait_timeout_s", value=CUT_WAIT_S)])
        future = state["set"]
        if future is None or not future.done():
            return False
        if not future.result().results[0].successful:
            raise RuntimeError(f"ilc_node refused wait_timeout_s={CUT_WAIT_S}: {future.result().results[0].reason}")
        return True

    def hook(handle):
        d = handle.driver
        if state["sub"] is None:
            state["sub"] = wire.subscribe(d, "ilc/status", on_status)
        _message, values = d.stage_state
        playing = values.get("state") == "playing" and values.get("trial") == str(after_trial + 1)
        if playing and state["playing_at"] is None:
            state["playing_at"] = time.monotonic()
        if at == "playing":
            now_at = playing
        else:
            now_at = state["playing_at"] is not None and \
                time.monotonic() >= state["playing_at"] + duration_s - END_LEAD_S
        if not events and lowered(d) and len(d.records) >= after_trial and now_at:
            net.cut(host)
            events.append(("cut", host, after_trial + 1, time.monotonic()))
        elif len(events) == 1 and time.monotonic() - events[0][3] >= cut_s:
            net.restore(host)
            events.append(("restored", host, len(d.records), time.monotonic()))
            report["cut_s"] = events[1][3] - events[0][3]
    return hook


HOOKS = {"cut": cut_hook}
CUT_AT = ("playing", "end")
END_LEAD_S = 0.3  # at="end": the link goes down this long before the trial's end


def cut_params(params: dict) -> dict:
    """A cut run's settings: real-time playback (the cut falls mid-trial), enough repeats."""
    p = {k: dict(v) for k, v in params.items()}
    p["stage_node"]["real_time_factor"] = 1.0
    p["ilc_node"]["max_repeats"] = CUT_REPEATS
    p["estimator_node"]["trial_timeout_s"] = CUT_WAIT_S / 2
    return p


def run_cut(params: dict, out: str, host: str, cut_s: float = 5.0, after_trial: int = 1, at: str = "playing") -> dict:
    """Experiment D on THREE_HOSTS, host's link cut for cut_s from the start of trial after_trial + 1
    (at="playing") or from just before its end (at="end": the trial's end and its estimate are still to
    come), see cut_params and cut_hook."""
    _fresh(out)
    t0 = time.monotonic()
    with netns.TestNet(tuple(THREE_HOSTS)) as net:
        summary = run_on_hosts(cut_params(params), net, THREE_HOSTS, run_dir=out,
                               hook={"kind": "cut", "host": host, "after_trial": after_trial, "cut_s": cut_s, "at": at,
                                     "duration_s": params["ilc_node"]["duration_s"]})
    rep = summary["hook"]
    return {"summary": summary, "events": [e[:3] for e in rep.get("events", [])],
            "missing": [tuple(m) for m in rep.get("missing", [])], "cut_s": rep.get("cut_s"),
            "wall_s": time.monotonic() - t0, "bag": bag_trials(os.path.join(out, "bag"))}
