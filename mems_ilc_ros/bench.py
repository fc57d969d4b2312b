"""`make bench`: speed figures measured side by side in one run, each with its goal and its ratio.

* arrays of 1, 4, 16, 64 devices in one 1280x1024 frame: rendering (every device in one evaluation
  against device by device), matching (near the prediction against the full window), how both scale
  with the number of devices, how far the two matchings' positions are apart, and a 64-device run
  of D in the core with and without the prediction
* linear cost: the core's cost per simulated second for trials of 2 s to 600 s, and its cost per trial
  over 3000 trials (the last against the first)
* estimator: KF + RTS smoother + beta search over one 2-s trial at 1 kHz against the floor of the
  same recursion with cached gains (open-loop filter, forward pass, smoother), and filterpy's forward pass
* experiment D: the core, the graph in one process (with and without recording the bag, on the
  EventsExecutor and on rclpy's SingleThreadedExecutor) and one process per node; real-time factor
  (RTF) = simulated seconds / wall seconds
* `mems-ilc run` of D as a whole process (core and graph) and the graph's cold start
* the graph's wall time per simulated second for trials of 2 s and longer
* the graph with arrays of devices, up to 256 in a taller frame

Times are the best of several repeats (wall clock; CPU time for the trial lengths). The machine may be
shared: ratios taken in the same run are the figures to compare.
"""
from __future__ import annotations

import argparse
import os
import time
from contextlib import contextmanager

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as mems-ilc (cli.py), before numpy loads

import numpy as np  # noqa: E402

from .core.params import from_schema  # noqa: E402

SIZES = (1, 4, 16, 64)


def _best(fn, repeat=5, number=1, clock=time.perf_counter):
    times = []
    for _ in range(repeat):
        t0 = clock()
        for _ in range(number):
            fn()
        times.append((clock() - t0) / number)
    return min(times)


def _best_side_by_side(fns: dict, repeat=5, number=1, clock=time.perf_counter) -> dict:
    """_best of each of fns, timed in turns (one round of every fn, then the next round), so that a
    machine that speeds up or slows down during the bench moves every figure alike and their ratios
    stay fair."""
    best = {k: float("inf") for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            best[k] = min(best[k], _best(fn, repeat=1, number=number, clock=clock))
    return best


def _in_own_process(name: str, *args) -> list:
    """The rows of section `name` measured in a process of its own, as a `mems-ilc run` has one: after the
    array sections in the bench's process (frames of 256 devices, their caches, a grown heap) the graph's
    D ran about 1.1x slower and the core's about 1.1x faster than in a fresh process."""
    import json
    import subprocess
    import sys

    code = (f"import json, sys; from mems_ilc_ros import bench; "
            f"sys.stdout.write('ROWS' + json.dumps(bench.{name}(*{list(args)!r})) + '\\n')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    line = next((line for line in proc.stdout.splitlines() if line.startswith("ROWS")), None)
    if proc.returncode or line is None:  # what the section's process said, not the command line
        raise RuntimeError(f"{name}: exit {proc.returncode}: {_error_of(proc.stderr)}")
    return [tuple(r) for r in json.loads(line[4:])]


def _error_of(stderr: str) -> str:
    """A failed process's error: the exception line of its last traceback (lines written after it, a
    node's warnings at exit, say, are not it), else its last three lines."""
    lines = stderr.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith("Traceback (most recent call last):")]
    if starts:
        tail = [line for line in lines[starts[-1] + 1:] if line.strip() and not line[0].isspace()]
        if tail:
            return tail[0]
    said = [line for line in lines if line.strip()]
    return " | ".join(said[-3:]) if said else "no error text"


def _goal(ok: bool, text: str) -> str:
    return f"[goal {text}: {'met' if ok else 'NOT met'}]"


def _d_path():
    from .paper import config_dir
    return os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")


# ---------------------------------------------------------------- arrays: rendering and matching
def bench_arrays(sizes=SIZES):
    from .core.rng import stream
    from .core.vision import Camera, CameraParams, Renderer

    rows, fns = [], {}
    worst = 0.0
    for n in sizes:
        cam = Camera(from_schema(CameraParams), n, seed=0)
        rng = np.random.default_rng(n)
        expo = rng.uniform(0.0, 70.0, (n, 1)) + np.linspace(0.0, 0.3, 5)[None, :]
        one_by_one = Renderer(cam.params, cam.rest_px, batched=False)
        frames = [cam.frame(expo + rng.uniform(-2, 2, (n, 1)), 1, f) for f in range(3)]
        full = [cam.matcher.match(f) for f in frames]
        preds = [np.stack([m.x_um + rng.uniform(-4, 4, n), m.y_um + rng.uniform(-1, 1, n)], 1) for m in full]
        near = [cam.matcher.match(f, p) for f, p in zip(frames, preds)]
        for a, b in zip(full, near):
            ok = a.accepted & b.accepted
            worst = max(worst, float(np.max(np.abs(a.x_um[ok] - b.x_um[ok]), initial=0.0)))
        band = cam.matcher.rows_read((cam.params.height_px, cam.params.width_px))
        fns[n] = {"render": lambda r=cam.renderer, e=expo: r.render(e, stream(0, "bench")),
                  "render_band": lambda r=cam.renderer, e=expo, b=band: r.render(e, stream(0, "bench"), rows=b),
                  "render_old": lambda r=one_by_one, e=expo: r.render(e, stream(0, "bench")),
                  "full": lambda m=cam.matcher, f=frames[0]: m.match(f),
                  "near": lambda m=cam.matcher, f=frames[0], p=preds[0]: m.match(f, p)}
    # every size and kind in turns: the linearity ratios compare figures taken side by side
    t = _best_side_by_side({(n, k): fn for n in sizes for k, fn in fns[n].items()}, repeat=15, number=2)
    render, render_old, band = ({n: t[(n, k)] for n in sizes} for k in ("render", "render_old", "render_band"))
    match_full, match_near = ({n: t[(n, k)] for n in sizes} for k in ("full", "near"))
    for n in sizes:
        rows.append((f"{n:3d} devices: rendering a noisy frame, all devices at once", render[n] * 1e3, "ms",
                     f"device by device {render_old[n] * 1e3:.2f} ms: {render_old[n] / render[n]:.1f}x faster; "
                     f"the matcher's rows only {band[n] * 1e3:.2f} ms "
                     + (_goal(render[n] <= 5e-3, "<= 5 ms at 64") if n == 64 else "")))
        rows.append((f"{n:3d} devices: matching near the prediction", match_near[n] * 1e3, "ms",
                     f"full window {match_full[n] * 1e3:.2f} ms: {match_full[n] / match_near[n]:.1f}x faster "
                     + (_goal(match_near[n] <= 8e-3, "<= 8 ms at 64") if n == 64 else "")))
    if len(sizes) >= 3:
        a, b, c = sizes[-3:]
        for name, t in (("rendering", render), ("matching near the prediction", match_near)):
            lo, hi = (t[b] - t[a]) / (b - a), (t[c] - t[b]) / (c - b)
            rows.append((f"{name}: cost per added device, {b}..{c} against {a}..{b}", hi / lo, "x",
                         f"{hi * 1e6:.0f} us against {lo * 1e6:.0f} us a device "
                         + _goal(1 / 1.5 <= hi / lo <= 1.5, "linear: within 1.5x")))
    jitter = from_schema(CameraParams).jitter_um
    rows.append(("matching near the prediction: max |x - full-window x|", worst, "um",
                 f"{worst / jitter:.1e} of the jitter " + _goal(worst <= 1e-3 * jitter, "<= 1e-3 of the jitter")))
    return rows


@contextmanager
def _timed_matching(log):
    """Time every Matcher.match and count the devices found in a small window (MatchResult.near)."""
    from .core import vision

    real = vision.Matcher.match

    def timed(self, frame, predicted_um=None):
        t0 = time.perf_counter()
        out = real(self, frame, predicted_um)
        log["s"] += time.perf_counter() - t0
        log["frames"] += 1
        log["near"] += int(out.near.sum())
        log["devices"] += len(out.near)
        return out
    vision.Matcher.match = timed
    try:
        yield log
    finally:
        vision.Matcher.match = real


def bench_array_run(n=64, trials=3):
    """A run of D with n devices in the core: matching per frame over the whole run, prediction on and off."""
    from .core import build, runner
    from .core.params import load_experiment

    params = load_experiment(_d_path(), {"seed": 0, "n_stages": n, "trials": trials})
    real_camera = build.Camera
    out = {}
    for predict in (True, False):
        build.Camera = lambda *a, **k: real_camera(*a, predict=predict, **k)
        try:
            with _timed_matching({"s": 0.0, "frames": 0, "near": 0, "devices": 0}) as log:
                t0 = time.perf_counter()
                summary = runner.run_core(params)
                log["wall"] = time.perf_counter() - t0
        finally:
            build.Camera = real_camera
        out[predict] = (log, summary)
    on, off = out[True][0], out[False][0]
    per_on, per_off = on["s"] / on["frames"], off["s"] / off["frames"]
    diff = max(abs(a[k] - b[k]) for a, b in zip(out[True][1]["trials"], out[False][1]["trials"])
               for k in ("rms_100hz_um", "rms_estimator_um"))
    return [(f"{n} devices, {trials} trials of D (core): matching per frame, whole run", per_on * 1e3, "ms",
             f"{on['near'] / on['devices']:.0%} of the devices found in a small window; without prediction "
             f"{per_off * 1e3:.2f} ms: {per_off / per_on:.1f}x; run {off['wall']:.1f} s -> {on['wall']:.1f} s; "
             f"figures differ by {diff:.1e} um"
             )]


# ---------------------------------------------------------------- linear cost in the trial's length
def bench_trial_length(durations=(2.0, 30.0, 600.0)):
    from .core.runner import run_core
    from .core.params import load_experiment

    run_core(load_experiment(_d_path(), {"seed": 0, "trials": 2}))  # warm-up
    params = {d: load_experiment(_d_path(), {"seed": 0, "trials": 2, "duration_s": d}) for d in durations}
    # CPU time of the process: a run of minutes on a shared machine sees the load change in wall time. The
    # short runs in turns, 5 rounds: timed 3 times in a row, the 2-s runs' best moved 12-22 ms a simulated
    # second from process to process (both slow and fast patches lasted all three); the long ones once
    short = [d for d in durations if d <= 30]
    t = _best_side_by_side({d: (lambda d=d: run_core(params[d])) for d in short}, repeat=5, clock=time.process_time)
    t.update({d: _best(lambda d=d: run_core(params[d]), repeat=1, clock=time.process_time)
              for d in durations if d not in short})
    rows, per_s = [], {}
    for d in durations:
        per_s[d] = t[d] / (2 * d)
        rows.append((f"core, 2 trials of {d:g} s: CPU per simulated second", per_s[d] * 1e3, "ms", ""))
    ratio = max(per_s.values()) / min(per_s.values())
    rows.append((f"CPU per simulated second, {min(durations):g} s to {max(durations):g} s trials: max / min",
                 ratio, "x", _goal(ratio <= 1.5, "flat within 1.5x")))
    return rows


def bench_trial_count(trials=3000, duration_s=0.1, window=200):
    """The core's CPU per trial over a long run of short trials: its last `window` trials against its first
    (a trial's cost must not grow with the trials before it)."""
    from .core.runner import run_core
    from .core.params import load_experiment

    marks = []
    params = load_experiment(_d_path(), {"seed": 0, "trials": trials, "duration_s": duration_s})
    run_core(params, on_trial=lambda _s: marks.append(time.process_time()))
    per = np.diff(marks)
    first, last = float(np.median(per[:window])), float(np.median(per[-window:]))
    return [(f"core, {trials} trials of {duration_s:g} s: CPU per trial, trials 2-{window + 1}", first * 1e3, "ms", ""),
            (f"  the last {window} against the first", last / first, "x",
             f"{last * 1e3:.2f} ms a trial {_goal(last <= 1.5 * first, 'flat within 1.5x')}")]


# ---------------------------------------------------------------- estimator
def bench_estimator():
    from filterpy.kalman import KalmanFilter
    from scipy.signal import lfilter

    from .core import estimator as est_mod
    from .core.estimator import Estimator, EstimatorParams, forward, smooth
    from .core.plant import TrueStage, TrueStageParams, static_map

    st = TrueStage(1e-3, from_schema(TrueStageParams), seed=0)
    t = np.arange(2000) * 1e-3
    u = (4.4 + 0.6 * np.sin(2 * np.pi * 4 * t))[None, :]
    x = st.run(u, 1).x
    y = np.full((1, 2001), np.nan)
    y[0, ::100] = x[0, ::100] + 0.22 * np.random.default_rng(0).standard_normal(21)
    p = from_schema(EstimatorParams, beta_correction=True)
    est = Estimator(p)

    def cold():
        est_mod._gains_cached.cache_clear()
        est.run(u, y, 1.0)
    mask = np.isfinite(y[0])
    mask[0] = False
    G = est.gains_for(mask)
    y0 = np.where(np.isfinite(y), y, 0.0)

    def floor():  # the KF + RTS recursion with cached gains, at a known beta: open loop, forward, smoother
        prior = np.zeros((1, 2001))
        prior[:, 1:] = lfilter([est.b_unit], [1.0, -est.a_d], static_map(u), axis=1)
        return smooth(G, forward(G, prior, y0))
    # ours and the floor in turns, many rounds of 20 calls (a round's best moved 2x between benches
    # when each was timed once, apart); the cold runs in rounds of their own
    times = _best_side_by_side({"ours": lambda: est.run(u, y, 1.0), "floor": floor}, repeat=40, number=20)
    ours_warm, t_floor = times["ours"], times["floor"]
    ours_cold = _best(cold, repeat=7, number=5)
    v = static_map(u)[0]

    def filterpy_forward():
        kf = KalmanFilter(dim_x=1, dim_z=1, dim_u=1)
        kf.x = np.array([[0.0]]); kf.P = np.array([[p.p0_um2]]); kf.F = np.array([[est.a_d]])
        kf.B = np.array([[est.b_unit]]); kf.H = np.array([[1.0]])
        kf.Q = np.array([[p.q_um2]]); kf.R = np.array([[p.r_um2]])
        for k in range(2001):
            if k:
                kf.predict(u=np.array([[v[k - 1]]]))
            kf.update(None if np.isnan(y[0, k]) else np.array([[y[0, k]]]))
    fp = _best(filterpy_forward, repeat=3)
    passes = int(est.run(u, y, 1.0).passes[0])
    return [("estimator: filterpy KalmanFilter, forward pass only", fp * 1e3, "ms", ""),
            ("estimator: floor, the KF + RTS recursion with cached gains at a known beta", t_floor * 1e3, "ms", ""),
            (f"estimator: ours, KF + RTS + beta search ({passes} passes), gains cached", ours_warm * 1e3, "ms",
             f"{ours_warm / t_floor:.1f}x the floor {_goal(ours_warm <= 1.5 * t_floor, '<= 1.5x the floor')}; "
             f"{fp / ours_warm:.0f}x faster than filterpy's forward pass"),
            ("estimator: ours, same, gains computed afresh", ours_cold * 1e3, "ms",
             f"{ours_cold / t_floor:.1f}x the floor")]


# ---------------------------------------------------------------- experiment D through the graph
def bench_experiment_d(processes: bool):
    from .core.runner import run_core
    from .core.params import load_experiment
    from .graph import run_graph

    params = load_experiment(_d_path(), {"seed": 0})
    sim_s = params["ilc_node"]["trials"] * params["ilc_node"]["duration_s"]
    run_core(params)  # warm-up: imports, caches
    run_graph(params, record=False)  # warm-up of the graph in this process
    walls, last, cores = {}, {}, []
    for _ in range(3):  # the core and the three kinds in turn, so that a change of load reaches each alike
        cores.append(_best(lambda: run_core(params), repeat=1))
        for kind in (("events", True), ("events", False), ("single", False)):
            last[kind] = run_graph(params, record=kind[1], executor=kind[0])
            walls.setdefault(kind, []).append(last[kind]["wall_s"])
    t_core = min(cores)
    t_rec, t_graph, t_single = (min(w["trials"] for w in walls[k])
                                for k in (("events", True), ("events", False), ("single", False)))
    wait = min(w["to_first_play"] for w in walls[("events", True)])
    core = run_core(params)
    same = max(abs(a[k] - b[k]) for a, b in zip(core["trials"], last[("events", False)]["trials"])
               for k in ("rms_100hz_um", "rms_estimator_um"))
    rows = [("experiment D, core backend", t_core, "s", f"RTF {sim_s / t_core:.1f}x"),
            ("experiment D, graph in one process, recording the bag", t_rec, "s",
             f"RTF {sim_s / t_rec:.1f}x {_goal(sim_s / t_rec >= 40, '>= 40x')}; graph/core {t_rec / t_core:.2f} "
             f"{_goal(t_rec / t_core <= 1.5, '<= 1.5')}; best of 3"),
            ("  of which ilc/start to the stage playing trial 1", wait, "s",
             f"without it RTF {sim_s / (t_rec - wait):.1f}x, graph/core {(t_rec - wait) / t_core:.2f}"),
            ("experiment D, graph in one process, no recording", t_graph, "s",
             f"RTF {sim_s / t_graph:.1f}x; graph/core {t_graph / t_core:.2f} (neither writes a bag); "
             f"with / without recording {t_rec / t_graph:.2f}; "
             f"max |graph - core| {same:.1e} um {_goal(same <= 1e-9, '<= 1e-9')}"),
            ("experiment D, same, on rclpy's SingleThreadedExecutor", t_single, "s",
             f"RTF {sim_s / t_single:.1f}x; the EventsExecutor is {t_single / t_graph:.2f}x faster")]
    if processes:
        wall = min((run_graph(params, processes=True, record=False)["wall_s"] for _ in range(2)),
                   key=lambda w: w["trials"])
        t_proc = wall["trials"]
        rows.append(("experiment D, graph with one process per node", t_proc, "s",
                     f"RTF {sim_s / t_proc:.1f}x; graph/core {t_proc / t_core:.2f}; "
                     f"plus {wall['startup']:.1f} s to start the processes; best of 2"))
    return rows


# the skeleton of the graph's process without its work: the graph's imports of ROS, one context, its six
# nodes (each with its parameter services and /rosout), destroyed, and the exit mems-ilc takes (os._exit)
ROS_ALONE = """
import os, rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
import diagnostic_msgs.msg, rosgraph_msgs.msg, sensor_msgs.msg, std_msgs.msg
ctx = Context()
rclpy.init(context=ctx, args=[], signal_handler_options=SignalHandlerOptions.NO)  # as the graph's
nodes = [Node(name, context=ctx) for name in ("mems_ilc_driver", "stage_node", "camera_node", "estimator_node",
                                              "ilc_node", "trial_recorder")]
for n in nodes:
    n.destroy_node()
rclpy.try_shutdown(context=ctx)
os._exit(0)
"""


def bench_whole_process(repeat=3):
    """`mems-ilc run` of D from the command line to its exit, core and graph (recording), in turn; and
    the graph's cold start: the process's start to ilc/start, imports included. The package's bytecode
    is compiled first, as an installed package has it (pip and colcon compile it): an editable checkout
    run with PYTHONDONTWRITEBYTECODE would compile every module's source in every process."""
    import compileall
    import json
    import subprocess
    import sys
    import tempfile

    compileall.compile_dir(os.path.dirname(os.path.abspath(__file__)), quiet=1)
    walls, cold = {"core": [], "graph": [], "blas": [], "python": [], "ros": []}, []
    with tempfile.TemporaryDirectory(prefix="mems_ilc_bench_") as tmp:
        for i in range(repeat):  # every kind in each round, so that the differences below are side by side
            for kind in walls:
                out = os.path.join(tmp, f"{kind}{i}")
                t0 = time.perf_counter()
                if kind in ("python", "ros"):  # what ROS alone costs a process: python with numpy (which rclpy
                    # imports, as the core does), and the graph's skeleton
                    subprocess.run([sys.executable, "-c", "import numpy" if kind == "python" else ROS_ALONE],
                                   check=True, cwd=tmp, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"))  # as mems-ilc run's
                else:  # blas: the core with OpenBLAS on 2 threads (its default here)
                    env = dict(os.environ, OPENBLAS_NUM_THREADS="2" if kind == "blas" else "1")
                    subprocess.run([sys.executable, "-m", "mems_ilc_ros.cli", "run", _d_path(), "--out", out,
                                    "--backend", "graph" if kind == "graph" else "core"], check=True, env=env,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                walls[kind].append(time.perf_counter() - t0)
                if kind == "graph":
                    with open(os.path.join(out, "summary.json")) as fh:
                        cold.append(json.load(fh)["wall_s"]["cold_start"])
    t_core, t_graph, t_blas = min(walls["core"]), min(walls["graph"]), min(walls["blas"])
    t_py, t_ros = min(walls["python"]), min(walls["ros"])
    rows = [("mems-ilc run D, whole process, core backend", t_core, "s",
             f"best of {repeat}; with OpenBLAS on 2 threads {t_blas:.2f} s: {t_blas / t_core:.2f}x"),
            ("mems-ilc run D, whole process, graph recording the bag", t_graph, "s",
             f"graph/core {t_graph / t_core:.2f} {_goal(t_graph / t_core <= 1.5, '<= 1.5')}; best of {repeat}"),
            ("  a process of ROS alone: rclpy and the messages imported, the graph's 6 nodes made (bare) and gone",
             t_ros, "s", f"python importing numpy {t_py:.2f} s; ROS alone at least {t_ros - t_py:.2f} s of the "
                         f"{0.5 * t_core:.2f} s over the core the goal allows the graph (it takes {t_graph - t_core:.2f} s)")]
    if all(c is not None for c in cold):
        rows.append(("mems-ilc run D, graph: process start to ilc/start (cold start, bytecode compiled)", min(cold),
                     "s", f"worst {max(cold):.2f} s {_goal(min(cold) < 1.0, '< 1 s')}"))
    return rows


def bench_graph_trial_length(durations=(2.0, 60.0)):
    """The graph in one process: wall time per simulated second for trials of 2 s and longer."""
    from .core.params import load_experiment
    from .graph import run_graph

    rows, per_s = [], {}
    for d in durations:
        trials = 2 if d <= 10 else 1
        params = load_experiment(_d_path(), {"seed": 0, "trials": trials, "duration_s": d})
        walls = [run_graph(params, record=False)["wall_s"]["trials"] for _ in range(2 if d <= 10 else 1)]
        per_s[d] = min(walls) / (trials * d)
        rows.append((f"graph, {trials} trial(s) of {d:g} s: wall per simulated second", per_s[d] * 1e3, "ms", ""))
    ratio = max(per_s.values()) / min(per_s.values())
    rows.append((f"graph: wall per simulated second, {min(durations):g} s to {max(durations):g} s trials: max / min",
                 ratio, "x", _goal(ratio <= 1.5, "flat within 1.5x")))
    return rows


def bench_graph_arrays(sizes=SIZES, big=(256, 4096)):
    """The graph in one process with arrays of devices: 3 trials of D; and `big` devices in a frame of
    1280 x big[1] px (the frame size is a camera_node parameter)."""
    from .core.params import load_experiment
    from .graph import run_graph

    path = _d_path()
    rows = []
    # (devices, trials): 3 trials of every size; and 64 over D's own trials too, where trial 2 (whose tips
    # are far from trial 1's) is 1 of 14 learnt trials, not 1 of 2
    runs = [(n, 3) for n in sizes] + ([(big[0], 3)] if big else []) + ([(64, None)] if 64 in sizes else [])
    for n, trials in runs:
        params = load_experiment(path, {"seed": 0, "n_stages": n, **({"trials": trials} if trials else {})})
        label = f"{n:3d} devices"
        if n not in sizes:
            params["camera_node"]["height_px"] = big[1]
            params["ilc_node"]["wait_timeout_s"] = 60.0  # a trial of 2 s may take longer than the default wait
            label += f", 1280x{big[1]} frame"
        played = params["ilc_node"]["trials"]
        sim_s = played * params["ilc_node"]["duration_s"]
        try:
            wall = run_graph(params, record=False)["wall_s"]["trials"]
        except Exception as exc:  # noqa: BLE001 - the row says why; the other sizes still run
            rows.append((f"{label}: graph in one process failed: {exc}"[:84], 0.0, "", ""))
            continue
        goal = {64: _goal(sim_s / wall >= 5, ">= 5x at 64"), big[0] if big else None: _goal(sim_s / wall >= 1, ">= 1x")}
        what = f"{played} trials of D" if trials else f"D's {played} trials"
        rows.append((f"{label}: graph in one process, {what}", wall, "s", f"RTF {sim_s / wall:.1f}x " + goal.get(n, "")))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m mems_ilc_ros.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--no-processes", action="store_true", help="skip the one-process-per-node run")
    ap.add_argument("--no-graph", action="store_true", help="skip every graph run")
    ap.add_argument("--quick", action="store_true", help="trials of 2 s to 120 s for the linear cost (not 600 s)")
    ns = ap.parse_args(argv)
    sections = [bench_arrays, bench_array_run,
                lambda: bench_trial_length((2.0, 30.0, 120.0) if ns.quick else (2.0, 30.0, 600.0)),
                bench_trial_count, bench_estimator]  # 3000 trials in --quick too: 600 hid a 1.26x growth
    if not ns.no_graph:
        # the graph's sections each in a process of its own (_in_own_process); the whole process's runs
        # are processes of their own anyway
        sections += [lambda: _in_own_process("bench_experiment_d", not ns.no_processes), bench_whole_process,
                     lambda: _in_own_process("bench_graph_trial_length", (2.0, 30.0) if ns.quick else (2.0, 60.0)),
                     lambda: _in_own_process("bench_graph_arrays")]
    width = 84
    print(f"{'what':<{width}}  {'value':>10}     ratio, goal", flush=True)
    failed = 0
    for section in sections:  # each row as soon as it is measured; a section that fails says so
        try:
            rows = section()
        except Exception as exc:  # noqa: BLE001 - the other sections still run
            failed += 1
            rows = [(f"{getattr(section, '__name__', 'a section')} failed"[:width], 0.0, "",
                     f"{type(exc).__name__}: {exc}")]  # the whole error in the note column
        for name, value, unit, note in rows:
            print(f"{name:<{width}}  {value:10.3f} {unit:<3} {note}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
