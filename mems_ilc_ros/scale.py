"""`make scale`: the graph over processes, test hosts and cameras, and on a bad network, in one table.

    python -m mems_ilc_ros.scale --out runs/scale [--trials-256 N]

Rows: experiment D in one process (the reference), one process per node, over three test hosts;
an array of 256 devices on one camera (one process), on 4 cameras in 4 processes, and on 4 cameras
over 5 test hosts (a control host, a host per camera). Columns: real-time factor (sim seconds of
the trials per wall second), messages a second (those in the run's bag, over the trials' wall time),
the figures against the one-process run (D: 1e-9; the array: every device against the one-camera
run, noise off, 1e-6 um), trials lost. Then the fault rows: host b's link lossy (5 %, 20 +- 5 ms),
host b's and host c's link cut for 5 s mid-run. Needs root and `ip netns` for the host rows (they
are reported as not run, with the reason, where these are missing).
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

from . import cameras, netfaults, netns
from .arrays import agreement, noise_off, with_shared
from .core.params import load_experiment
from .graph import run_graph
from .multihost import THREE_HOSTS, run_on_hosts
from .paper import config_dir

D_TOL, ARRAY_TOL = 1e-9, 1e-6


def _d_params(seed):
    return load_experiment(os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml"), {"seed": seed})


def _array_params(seed, n, trials):
    p = load_experiment(os.path.join(config_dir(), "array_d_4stages_beta.yaml"), {"seed": seed})
    p = noise_off(with_shared(p, n_stages=n))
    p["ilc_node"]["trials"] = trials
    return p


def _bag_count(run_dir):
    return cameras._bag_messages(os.path.join(run_dir, "bag"))


def _row(layout, params, trials_wall_s, messages, diff, tol, lost):
    ip = params["ilc_node"]
    sim_s = ip["trials"] * ip["duration_s"]
    equal = "reference" if diff is None else f"{'yes' if diff <= tol else 'NO'} ({diff:.1e})"
    return (layout, f"{sim_s / trials_wall_s:.2f}", f"{messages / trials_wall_s:.0f}", equal, str(lost))


def _lost(summary, params, bag=None):
    n = params["ilc_node"]["trials"]
    have = {t["trial"] for t in summary["trials"]}
    if bag is not None:
        have &= set(bag)
    return n - len(have)


def _fresh(path):
    if os.path.exists(path):
        shutil.rmtree(path)
    return path


def d_rows(out, seed, say):
    p = _d_params(seed)
    rows = []
    say("D, one process ...")
    d = _fresh(os.path.join(out, "d_1proc"))
    ref = run_graph(p, run_dir=d, record=True)
    rows.append(_row("1 host, 1 process, 1 camera, 1 device", p, ref["wall_s"]["trials"], _bag_count(d),
                     None, D_TOL, _lost(ref, p)))
    say("D, one process per node ...")
    d = _fresh(os.path.join(out, "d_procs"))
    s = run_graph(p, processes=True, run_dir=d, record=True)
    rows.append(_row("1 host, 6 processes, 1 camera, 1 device", p, s["wall_s"]["trials"], _bag_count(d),
                     cameras.max_device_difference(ref, s), D_TOL, _lost(s, p)))
    why = netns.unavailable_reason()
    if why:
        rows.append(("3 hosts, 6 processes, 1 camera, 1 device", "not run", "", why, ""))
        return rows, ref, None
    say("D, three hosts ...")
    d = _fresh(os.path.join(out, "d_3hosts"))
    with netns.TestNet(tuple(THREE_HOSTS)) as net:
        s = run_on_hosts(p, net, THREE_HOSTS, run_dir=d)
    rows.append(_row("3 hosts, 6 processes, 1 camera, 1 device", p, s["wall_s"]["trials"], _bag_count(d),
                     cameras.max_device_difference(ref, s), D_TOL, _lost(s, p)))
    return rows, ref, s


def array_rows(out, seed, trials, say):
    n, cams = 256, 4
    p = _array_params(seed, n, trials)
    rows = []
    say(f"{n} devices, one camera, one process ...")
    d = _fresh(os.path.join(out, "a_1cam"))
    one = run_graph(cameras.one_camera(p), run_dir=d, record=True)
    rows.append(_row(f"1 host, 1 process, 1 camera, {n} devices", p, one["wall_s"]["trials"], _bag_count(d),
                     None, ARRAY_TOL, _lost(one, p)))
    modes = [("processes", f"1 host, {cams} processes, {cams} cameras, {n} devices")]
    why = netns.unavailable_reason()
    modes.append(("hosts", f"{cams + 1} hosts, {cams * 5 + cams} processes, {cams} cameras, {n} devices"))
    for mode, layout in modes:
        if mode == "hosts" and why:
            rows.append((layout, "not run", "", why, ""))
            continue
        say(f"{n} devices, {cams} cameras, {mode} ...")
        r = cameras.run_groups(p, cams, mode, _fresh(os.path.join(out, f"a_{mode}")),
                               domain_base=int(os.environ.get("ROS_DOMAIN_ID", "0")) + 1)
        wall = max(g["wall_s"]["trials"] for g in r["groups"])
        msgs = sum(g["bag_messages"] for g in r["groups"])
        lost = max(_lost(g, p) for g in r["groups"])
        rows.append(_row(layout, p, wall, msgs, cameras.max_device_difference(one, r["merged"]), ARRAY_TOL, lost))
    return rows


NOISE_SEEDS = (0, 1, 2, 3, 4)


def noise_rows(trials, say, n=256, cams=4, seeds=NOISE_SEEDS):
    """Noise on: every device on its group's camera against all on one camera, over seeds (the core
    runner: the graph's figures to 1e-9), in the style of `mems-ilc arrays` summed up over the devices:
    (figure, devices within the noise, largest difference and that device's noise, median of both)."""
    import numpy as np
    p = load_experiment(os.path.join(config_dir(), "array_d_4stages_beta.yaml"))
    p = with_shared(p, n_stages=n)
    p["ilc_node"]["trials"] = trials
    say(f"{n} devices, noise on: {cams} cameras against one, seeds {', '.join(map(str, seeds))} (core) ...")
    cmp = cameras.compare(p, cams, seeds)
    rows = []
    for field, label in (("rms_100hz_um", "final total RMS"), ("rms_estimator_um", "final estimator RMS")):
        g = agreement(cmp, field)
        worst, noise = g["worst"], g["noise"]
        i = int(np.argmax(worst / noise))
        rows.append((label, f"{int(np.sum(g['within']))} of {n}",
                     f"{worst[i]:.4f} um (device {i}; its noise {noise[i]:.4f} um)",
                     f"{np.median(worst):.4f} um / {np.median(noise):.4f} um"))
    return rows


def fault_rows(out, seed, clean, spread, say):
    """The bad-network rows: (fault, what happened, figures, trials lost, every trial once in the bag)."""
    why = netns.unavailable_reason()
    if why:
        return [("bad network", "not run", why, "", "")]
    p = _d_params(seed)
    rows = []
    say("D, three hosts, host b's link lossy ...")
    r = netfaults.run_lossy(p, os.path.join(out, "f_lossy"))
    fw, s = r["forwarded"], r["summary"]
    diff = cameras.max_device_difference(clean, s)
    cost = s["wall_s"]["trials"] / spread["wall_s"]["trials"]
    rows.append(("host b: 5 % loss, 20 +- 5 ms", f"{fw['dropped']} of {fw['frames']} frames dropped; trials "
                 f"{s['wall_s']['trials']:.1f} s against {spread['wall_s']['trials']:.1f} s on the clean 3 hosts "
                 f"(x{cost:.2f})",
                 f"{'same' if diff <= D_TOL else 'DIFFERENT'} ({diff:.1e})", str(_lost(s, p, r["bag"])),
                 "yes" if netfaults.once_in_bag(r) else "NO"))
    for host, at in (("b", "playing"), ("c", "playing"), ("c", "end")):
        say(f"D, three hosts, host {host}'s link cut for 5 s ...")
        r = netfaults.run_cut(p, os.path.join(out, f"f_cut_{host}_{at}"), host, cut_s=5.0, after_trial=3, at=at)
        s = r["summary"]
        cut_trial = r["events"][0][2] if r["events"] else None
        named = sorted({m for t, m in r["missing"] if t == cut_trial})
        att = s["trials"][cut_trial - 1]["attempts"] if cut_trial and len(s["trials"]) >= cut_trial else None
        when = "in" if at == "playing" else "at the end of"  # end: 0.3 s before the trial's end
        rows.append((f"host {host}: link down {r['cut_s']:.1f} s {when} trial {cut_trial}",
                     f"ILC reported missing: {', '.join(named) or 'nothing'}; trial {cut_trial} played "
                     f"{att} times; real-time playback",
                     (f"first {cut_trial - 1} trials {_same_until(clean, s, cut_trial - 1)}; later ones from "
                      "a replayed attempt (its own camera noise)") if att and att > 1 else
                     f"all {_same_until(clean, s, len(s['trials']))} (the data came late, in full: no replay)",
                     str(_lost(s, p, r["bag"])), "yes" if netfaults.once_in_bag(r) else "NO"))
    return rows


def _same_until(a, b, k):
    diff = cameras.max_device_difference({"trials": a["trials"][:k]}, {"trials": b["trials"][:k]})
    return f"{'same' if diff <= D_TOL else 'DIFFERENT'} ({diff:.1e})"


def table(rows, head):
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mems_ilc_ros.scale", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/scale")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials-256", type=int, default=3, help="trials of the 256-device speed runs")
    ap.add_argument("--trials-noise", type=int, default=15,
                    help="trials of the noise-on comparison (core runner, 5 seeds: about 6 min with 15)")
    ns = ap.parse_args(argv)
    os.makedirs(ns.out, exist_ok=True)
    t0 = time.monotonic()

    def say(line):
        print(f"[{time.monotonic() - t0:6.0f} s] {line}", flush=True)

    rows, ref, spread = d_rows(ns.out, ns.seed, say)
    rows += array_rows(ns.out, ns.seed, ns.trials_256, say)
    noise = noise_rows(ns.trials_noise, say)
    faults = fault_rows(ns.out, ns.seed, ref, spread, say)
    text = (table(rows, ("layout (hosts, processes, cameras, devices)", "real-time factor", "messages a second",
                         "figures equal to one process", "trials lost"))
            + f"\n\nNoise on: 256 devices on 4 cameras against one camera, seeds {', '.join(map(str, NOISE_SEEDS))}, "
            f"{ns.trials_noise} trials (within the noise: the largest difference over the seeds at most the "
            "seed-to-seed std of the one-camera run):\n\n"
            + table(noise, ("figure", "devices within the noise", "largest difference against the noise",
                            "median difference / median noise"))
            + "\n\n" + table(faults, ("fault (experiment D, 3 hosts)", "what happened", "figures",
                                      "trials lost", "every trial once in the bag")) + "\n")
    with open(os.path.join(ns.out, "scale.md"), "w") as fh:
        fh.write(text)
    print("\n" + text + f"\nwrote {os.path.join(ns.out, 'scale.md')} ({time.monotonic() - t0:.0f} s)")
    bad = any("NO" in r[3] or r[4] not in ("0", "") for r in rows) or \
        any(not r[1].startswith(f"{256} of") for r in noise) or \
        any(r[3] != "0" or r[4] == "NO" for r in faults if r[1] != "not run")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
