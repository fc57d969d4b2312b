"""The `mems-ilc` command: run an experiment, or the paper's four, and write what they measured."""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor

from . import paper as paper_mod
from .core.params import ParamError, load_experiment


def _run_one(config: str, seed: int | None, backend: str, processes: bool, out: str | None,
             progress=None, domain_id: int | None = None, record: bool | None = None) -> dict:
    overrides = {"seed": seed} if seed is not None else None
    params = load_experiment(config, overrides)
    if backend == "core":
        from .core.runner import run_core
        summary = run_core(params, progress)
    else:
        from .graph import run_graph
        summary = run_graph(config, params, processes=processes, progress=progress, domain_id=domain_id,
                            run_dir=out, record=record)
    if out:
        _write_run(out, config, seed, summary)
    return summary


def _write_run(out, config, seed, summary):
    if out:
        os.makedirs(out, exist_ok=True)
        shutil.copyfile(config, os.path.join(out, "params.yaml"))
        if seed is not None:
            with open(os.path.join(out, "params.yaml"), "a") as fh:
                fh.write(f"# run with --seed {seed}\n")
        with open(os.path.join(out, "summary.json"), "w") as fh:
            json.dump(summary, fh, indent=2)


def _job(args):
    key, config, seed, backend, processes, out, domain_id, record = args
    t0 = time.perf_counter()
    summary = _run_one(config, seed, backend, processes, out, None, domain_id, record)
    return key, seed, summary, time.perf_counter() - t0


def cmd_run(ns) -> int:
    def progress(line):
        print(line, flush=True)
    if ns.backend == "graph" and os.path.exists(os.path.join(ns.out, "bag")):
        raise ValueError(f"{ns.out}/bag exists: choose a new --out directory (bags are never overwritten)")
    from .graph import GraphInterrupted
    signal.signal(signal.SIGTERM, _terminate)  # SIGTERM unwinds like Ctrl-C
    try:
        summary = _run_one(ns.config, ns.seed, ns.backend, ns.processes, ns.out, progress,
                           record=False if ns.no_record else None)
    except GraphInterrupted as exc:
        done = exc.summary["trials"] if exc.summary else []
        if exc.summary:
            _write_run(ns.out, ns.config, ns.seed, dict(exc.summary, interrupted=True))
        print(f"interrupted by signal {exc.signum} after {len(done)} completed trials; "
              f"summary.json and the bag hold them", file=sys.stderr)
        return 130
    print(f"wrote {os.path.join(ns.out, 'summary.json')}  (experiment {summary['experiment']}, "
          f"seed {summary['seed']}, backend {summary['backend']})")
    if os.path.isdir(os.path.join(ns.out, "bag")):
        print(f"bag: {os.path.join(ns.out, 'bag')}  (mems-ilc report {ns.out} draws its figures)")
    return 0


def _terminate(signum, _frame):
    raise KeyboardInterrupt(f"signal {signum}")


def cmd_report(ns) -> int:
    from .report import report
    summary = report(ns.dir)
    out = os.path.join(ns.dir, "report")
    print(f"{len(summary['trials'])} completed trials read from {os.path.join(ns.dir, 'bag')}; "
          f"figures and table.md in {out}")
    for f in sorted(os.listdir(out)):
        print(f"  {os.path.join(out, f)}")
    return 0


def cmd_paper(ns) -> int:
    seeds = [int(s) for s in ns.seeds.split(",")]
    cdir = paper_mod.config_dir()
    jobs = []
    for i, exp in enumerate(paper_mod.EXPERIMENTS + paper_mod.BEYOND + paper_mod.ARRAYS + paper_mod.DEVICES):
        for s in seeds:
            out = os.path.join(ns.out, f"{os.path.splitext(exp.config)[0]}_seed{s}")
            if ns.backend == "graph" and os.path.exists(os.path.join(out, "bag")):
                shutil.rmtree(out)  # `paper` owns its run directories and starts them afresh
            jobs.append((exp.key, os.path.join(cdir, exp.config), s, ns.backend, ns.processes, out,
                         None if ns.backend == "core" else 100 + len(jobs) % 100, False if ns.no_record else None))
    results = {}
    print(f"running experiments A-D, seeds {ns.seeds}, backend {ns.backend}"
          f"{' (processes)' if ns.processes else ''}, {ns.jobs} at a time", flush=True)
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool:
        for key, seed, summary, secs in pool.map(_job, jobs):
            f = summary["final"]
            est = f["rms_estimator_um"]
            print(f"{key} seed {seed}: {len(summary['trials'])} trials, rms10 {f['rms_10hz_um']:.3f}  "
                  f"rms100 {f['rms_100hz_um']:.3f}  max {f['max_abs_100hz_um']:.2f}"
                  f"{'' if est is None else f'  est {est:.3f}'}  ({secs:.1f} s)", flush=True)
            results.setdefault(key, []).append(summary)
    text, ok = paper_mod.table(results, seeds)
    os.makedirs(ns.out, exist_ok=True)
    with open(os.path.join(ns.out, "table.md"), "w") as fh:
        fh.write(f"# mems_ilc_ros against the paper (backend {ns.backend})\n\n{text}\n")
    print()
    print(text)
    from .report import paper_figure
    fig = paper_figure(results, os.path.join(ns.out, "paper_comparison.png"))
    print(f"\nwrote {os.path.join(ns.out, 'table.md')} and {fig}")
    return 0 if ok or not ns.strict else 1


def cmd_arrays(ns) -> int:
    """An array against its devices run alone: equal with the noise off, within the noise with it on."""
    from .arrays import agreement_table, compare, max_difference, noise_off, single_stage
    from .core.runner import run_core
    seeds = [int(s) for s in ns.seeds.split(",")]
    params = load_experiment(ns.config)
    n = params["ilc_node"]["n_stages"]
    if n < 2:
        raise ValueError(f"{ns.config}: n_stages is {n}; an array has 2 or more")
    if ns.backend == "core":
        def run(p):
            return run_core(p, progress=lambda _line: None)
    else:
        from .graph import run_graph

        def run(p):
            return run_graph(ns.config, p, record=False)
    quiet = noise_off(params)
    print(f"{params['ilc_node']['experiment']}: {n} devices, backend {ns.backend}", flush=True)
    t0 = time.perf_counter()
    worst = max_difference(
        run(quiet), [run(single_stage(quiet, i)) for i in range(n)])
    print(f"noise off (pixel noise, scene jitter, trigger jitter, faults): largest |array - alone| over devices, "
          f"trials and figures {worst:.2e} um ({time.perf_counter() - t0:.1f} s)", flush=True)
    cmp = compare(params, seeds, run)
    tables = []
    for field, label in (("rms_100hz_um", "final total RMS"), ("rms_estimator_um", "final estimator RMS")):
        text, ok = agreement_table(cmp, field)
        tables.append((label, text, ok))
    lines = [f"# {params['ilc_node']['experiment']}: the array against its devices run alone", "",
             f"Noise off: largest difference {worst:.2e} um (goal <= 1e-6 um).", "",
             f"Noise on, seeds {ns.seeds} (backend {ns.backend}):"]
    for label, text, ok in tables:
        lines += ["", f"{label}:", "", text]
    out = "\n".join(lines)
    print(out)
    if ns.out:
        os.makedirs(ns.out, exist_ok=True)
        with open(os.path.join(ns.out, "arrays.md"), "w") as fh:
            fh.write(out + "\n")
        print(f"\nwrote {os.path.join(ns.out, 'arrays.md')}")
    return 0 if worst <= 1e-6 and all(ok for *_x, ok in tables) else 1


def cmd_faults(ns) -> int:
    from .faults import run_faults
    res = run_faults(ns.out, seed=ns.seed, kill=None if ns.kill == "none" else ns.kill, kill_each=ns.kill_each)
    print()
    print(res["table"])
    print(f"\nwrote {os.path.join(ns.out, 'faults.md')}")
    return 0 if res["ok"] else 1


def cmd_soak(ns) -> int:
    from .faults import run_soak
    res = run_soak(ns.trials, ns.seed)
    s = res["samples"][:-1]  # taken while the graph ran (the last one is after it shut down)
    mib = [rss / 2**20 for _, rss in s]
    first = next((m for (n, _), m in zip(s, mib) if n >= 50), mib[0])
    print(f"RSS before start {mib[0]:.1f} MiB, after trial {s[1][0] if len(s) > 1 else 0} {first:.1f} MiB, "
          f"after trial {s[-1][0]} {mib[-1]:.1f} MiB: {mib[-1] - first:+.1f} MiB over "
          f"{s[-1][0] - (s[1][0] if len(s) > 1 else 0)} trials (max {max(mib):.1f} MiB)")
    w = res["summary"]["wall_s"]["trials"]
    print(f"{len(res['summary']['trials'])} trials, {w:.1f} s wall, real-time factor "
          f"{len(res['summary']['trials']) * 2.0 / w:.1f}x")
    return 0


def cmd_identify(ns) -> int:
    """The paper's identification (section II) on the experiment's simulated device, 10 Hz frames only."""
    from .core import identify as idf
    from .core.plant import exposure_times
    params = load_experiment(ns.config)
    floats = lambda text: tuple(float(v) for v in text.split(","))  # noqa: E731
    tests = idf.Tests(n_ramps=ns.ramps, order=ns.order, offsets_v=floats(ns.offsets_v),
                      frequencies_hz=floats(ns.frequencies_hz), ramp_s=ns.ramp_s, record_s=ns.record_s)
    ident = idf.identify(params, tests, progress=lambda line: print(line, file=sys.stderr))
    idf.compare(ident, params)
    os.makedirs(ns.out, exist_ok=True)
    model_path = ns.model or os.path.join(ns.out, "model.yaml")
    ident.model.write(model_path, f"identified by `mems-ilc identify {ns.config}`\n(order {ns.order}, "
                                  f"{ns.ramps} ramps, {len(ident.sines)} sine tests, 10 Hz frames)")
    sp = params["stage_node"]
    figs = idf.figures(ident, ns.out, 1.0 / sp["control_rate_hz"],
                       exposure_times(0.0, sp["exposure_s"], sp["exposure_samples"]))
    table = idf.report_table(ident)
    with open(os.path.join(ns.out, "identification.md"), "w") as fh:
        fh.write(f"# identification of {params['stage_node']['experiment']}\n\n{table}\n")
    with open(os.path.join(ns.out, "identification.json"), "w") as fh:
        json.dump(idf.summary(ident), fh, indent=1)
    print(table)
    print(f"wrote {model_path}, {', '.join(figs)}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="mems-ilc", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run one experiment and write DIR/summary.json")
    r.add_argument("config", help="experiment parameter file (ROS 2 format)")
    r.add_argument("--out", required=True, help="run directory")
    r.add_argument("--seed", type=int, default=None, help="override the file's seed")
    r.add_argument("--backend", choices=("core", "graph"), default="graph",
                   help="graph: the ROS 2 node graph (records DIR/bag); core: the ROS-free library")
    r.add_argument("--processes", action="store_true", help="graph: each node in its own OS process")
    r.add_argument("--no-record", action="store_true", help="graph: leave the trial recorder out")
    r.set_defaults(func=cmd_run)
    rp = sub.add_parser("report", help="figures and table of a run, from its bag alone")
    rp.add_argument("dir", help="a run directory written by `mems-ilc run` (holds bag/)")
    rp.set_defaults(func=cmd_report)
    p = sub.add_parser("paper", help="run experiments A-D and compare with the paper")
    p.add_argument("--out", default="runs/paper")
    p.add_argument("--seeds", default="0,1,2,3,4")
    p.add_argument("--backend", choices=("core", "graph"), default="core")
    p.add_argument("--processes", action="store_true")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time")
    p.add_argument("--no-record", action="store_true", help="graph: do not record bags")
    p.add_argument("--strict", action="store_true", help="exit 1 when a figure is off by more than 35 %%")
    p.set_defaults(func=cmd_paper)
    ar = sub.add_parser("arrays", help="an array of stages against each device run alone (noise off and on)")
    ar.add_argument("config", nargs="?", default=os.path.join("config", "experiments", "array_d_4stages_beta.yaml"))
    ar.add_argument("--seeds", default="0,1,2,3,4")
    ar.add_argument("--backend", choices=("core", "graph"), default="core")
    ar.add_argument("--out", default="runs/arrays")
    ar.set_defaults(func=cmd_arrays)
    fa = sub.add_parser("faults", help="experiment D with faults injected, beside a fault-free run")
    fa.add_argument("--out", default="runs/faults")
    fa.add_argument("--seed", type=int, default=0)
    fa.add_argument("--kill", default="ilc_node", help="node to SIGKILL and restart mid-run",
                    choices=("stage_node", "camera_node", "estimator_node", "ilc_node", "trial_recorder", "none"))
    fa.add_argument("--kill-each", action="store_true", help="also kill and restart each node in a run of its own")
    fa.set_defaults(func=cmd_faults)
    so = sub.add_parser("soak", help="many trials of experiment D in one process, RSS along the way")
    so.add_argument("--trials", type=int, default=500)
    so.add_argument("--seed", type=int, default=0)
    so.set_defaults(func=cmd_soak)
    idn = sub.add_parser("identify", help="identify the model (pole, g(u)) from 10 Hz frames; write a model file")
    idn.add_argument("config", help="experiment parameter file whose device is identified")
    idn.add_argument("--out", required=True, help="directory for model.yaml, the table and Figs. 2-4")
    idn.add_argument("--backend", choices=("core",), default="core", help="core: the simulated device, no ROS")
    idn.add_argument("--ramps", type=int, default=15, help="gain-curve ramps (the paper: 15)")
    idn.add_argument("--order", type=int, default=6, help="order of the fitted g(u) (the paper: 6)")
    idn.add_argument("--model", default=None, help="where to write the model file (default DIR/model.yaml)")
    from .core.identify import Tests
    idn.add_argument("--offsets-v", default=",".join(map(str, Tests.offsets_v)), help="sine offsets A (V), a,b,..")
    idn.add_argument("--frequencies-hz", default=",".join(map(str, Tests.frequencies_hz)), help="sine frequencies (Hz)")
    idn.add_argument("--ramp-s", type=float, default=Tests.ramp_s, help="length of one ramp (s)")
    idn.add_argument("--record-s", type=float, default=Tests.record_s, help="frames fitted per sine test (s)")
    idn.set_defaults(func=cmd_identify)
    ns = ap.parse_args(argv)
    if getattr(ns, "processes", False) and ns.backend != "graph":
        ap.error("--processes needs --backend graph")
    try:
        return ns.func(ns)
    except (ParamError, ValueError, FileNotFoundError) as exc:
        print(f"mems-ilc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
