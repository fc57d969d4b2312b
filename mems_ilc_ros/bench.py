"""`make bench`: speed figures measured side by side in one run (goals in brackets).

* estimator: our KF + RTS smoother + beta search over one 2-s trial at 1 kHz against filterpy's
  KalmanFilter forward pass alone on the same data (goal: >= 50x faster while doing more)
* matcher: time per 1280x1024 frame with one device (goal: <= 5 ms), and rendering
* experiment D: wall time with the core backend, through the graph in one process and with
  one process per node; real-time factor = simulated seconds / wall seconds (goal: >= 20x in
  one process)
* arrays of 1, 4, 16, 64 stages in one frame: matching per frame (goal <= 50 ms at 64), estimator
  + ILC per trial, graph real-time factor (goal: 64 stages within real time)
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np


def _best(fn, repeat=5, number=1):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return min(times)


def bench_estimator():
    from filterpy.kalman import KalmanFilter

    from .core import estimator as est_mod
    from .core.estimator import Estimator, EstimatorParams
    from .core.params import from_schema
    from .core.plant import TrueStage, TrueStageParams, static_map

    st = TrueStage(1e-3, from_schema(TrueStageParams), seed=0)
    t = np.arange(2000) * 1e-3
    u = (4.4 + 0.6 * np.sin(2 * np.pi * 4 * t))[None, :]
    x = st.run(u, 1).x
    y = np.full((1, 2001), np.nan)
    y[0, ::100] = x[0, ::100] + 0.22 * np.random.default_rng(0).standard_normal(21)
    p = from_schema(EstimatorParams, beta_correction=True)
    est = Estimator(p)
    ours_warm = _best(lambda: est.run(u, y, 1.0), repeat=7, number=20)

    def cold():
        est_mod._gains_cached.cache_clear()
        est.run(u, y, 1.0)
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
            (f"estimator: ours, KF + RTS + beta search ({passes} passes), gains cached", ours_warm * 1e3, "ms",
             f"{fp / ours_warm:.0f}x faster [goal >= 50x]"),
            ("estimator: ours, same, gains computed afresh", ours_cold * 1e3, "ms", f"{fp / ours_cold:.0f}x faster")]


def bench_vision():
    from .core.params import from_schema
    from .core.rng import stream
    from .core.vision import Camera, CameraParams

    cam = Camera(from_schema(CameraParams), 1, seed=0)
    expo = np.full((1, 5), 25.0)
    frame = cam.frame(expo, 1, 0)
    match = _best(lambda: cam.matcher.match(frame), repeat=7, number=20)
    render = _best(lambda: cam.renderer.render(expo, stream(0, "bench")), repeat=7, number=10)
    return [("matcher: one device in a 1280x1024 frame", match * 1e3, "ms", "[goal <= 5 ms]"),
            ("renderer: one 1280x1024 frame with noise", render * 1e3, "ms", "")]


def bench_experiment_d(processes: bool):
    from .core.runner import run_core
    from .core.params import load_experiment
    from .graph import run_graph
    from .paper import config_dir

    path = os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")
    params = load_experiment(path, {"seed": 0})
    sim_s = params["ilc_node"]["trials"] * params["ilc_node"]["duration_s"]
    run_core(params)  # warm-up: imports, caches
    t0 = time.perf_counter()
    core = run_core(params)
    t_core = time.perf_counter() - t0
    run_graph(params, record=False)  # warm-up of the graph in this process
    graph = run_graph(params, record=False)
    t_graph = graph["wall_s"]["trials"]
    t_rec = run_graph(params, record=True)["wall_s"]["trials"]
    same = max(abs(a[k] - b[k]) for a, b in zip(core["trials"], graph["trials"])
               for k in ("rms_100hz_um", "rms_estimator_um"))
    rows = [("experiment D, core backend", t_core, "s", f"RTF {sim_s / t_core:.1f}x"),
            ("experiment D, graph in one process", t_graph, "s",
             f"RTF {sim_s / t_graph:.1f}x [goal >= 20x]; graph/core {t_graph / t_core:.2f}; max |diff| {same:.1e} um; "
             f"plus {graph['wall_s']['startup']:.2f} s start-up"),
            ("experiment D, graph in one process, recording the bag", t_rec, "s",
             f"RTF {sim_s / t_rec:.1f}x; with / without recording {t_rec / t_graph:.2f}")]
    if processes:
        wall = run_graph(params, processes=True, record=False)["wall_s"]
        t_proc = wall["trials"]
        rows.append(("experiment D, graph with one process per node", t_proc, "s",
                     f"RTF {sim_s / t_proc:.1f}x; graph/core {t_proc / t_core:.2f}; "
                     f"plus {wall['startup']:.1f} s to start the processes"))
    return rows


def bench_scaling(sizes=(1, 4, 16, 64)):
    """Arrays of stages in one frame: matching per frame, estimator + ILC per trial, graph RTF."""
    from .core.estimator import Estimator, EstimatorParams
    from .core.learner import Learner
    from .core.params import from_schema, load_experiment
    from .core.rng import stream
    from .core.vision import Camera, CameraParams
    from .graph import run_graph
    from .paper import config_dir

    path = os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")
    rows = []
    for n in sizes:
        cam = Camera(from_schema(CameraParams), n, seed=0)
        frame = cam.renderer.render(np.full((n, 5), 25.0), stream(0, "bench"))[0]
        match = _best(lambda: cam.matcher.match(frame), repeat=3, number=3)
        params = load_experiment(path, {"seed": 0})
        for node in params.values():
            node["n_stages"] = n
        params["ilc_node"]["trials"] = 3
        est = Estimator(from_schema(EstimatorParams, beta_correction=True))
        learner = Learner.from_params(params["ilc_node"], warn=lambda _m: None)
        u = np.full((n, 2000), 4.4)
        y = np.full((n, 2001), np.nan)
        y[:, 100::100] = 25.0 + 0.1 * np.random.default_rng(0).standard_normal((n, 20))
        def trial():
            er = est.run(u, y, np.ones(n))
            learner.learn(u, y[:, ::100], er.x_smooth)
        per_trial = _best(trial, repeat=3, number=3)
        wall = run_graph(params, record=False)["wall_s"]["trials"]
        rows.append((f"{n:3d} stages: matching one 1280x1024 frame", match * 1e3, "ms",
                     "[goal <= 50 ms at 64]" if n == 64 else ""))
        rows.append((f"{n:3d} stages: estimator + ILC per 2-s trial", per_trial * 1e3, "ms", ""))
        rows.append((f"{n:3d} stages: graph, 3 trials of D", wall, "s",
                     f"RTF {6.0 / wall:.1f}x" + (" [goal >= 1x at 64]" if n == 64 else "")))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m mems_ilc_ros.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--no-processes", action="store_true", help="skip the one-process-per-node run")
    ap.add_argument("--no-scaling", action="store_true", help="skip the arrays-of-stages table")
    ns = ap.parse_args(argv)
    rows = bench_estimator() + bench_vision() + bench_experiment_d(not ns.no_processes)
    if not ns.no_scaling:
        rows += bench_scaling()
    width = max(len(r[0]) for r in rows)
    print(f"{'what':<{width}}  {'time':>10}  ratio / note")
    for name, value, unit, note in rows:
        print(f"{name:<{width}}  {value:8.3f} {unit:<2} {note}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
