"""The `mems-ilc` command: run an experiment, or the paper's four, and write what they measured."""
from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import shutil
import signal
import sys
import time
import traceback

# one BLAS thread, set before numpy loads (a value already in the environment wins): the products of
# a run are small, and next to the nodes' threads on shared cores OpenBLAS's spinning workers cost
# far more than they save (a loaded 2-core machine: experiment D 2-3x slower with them)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from . import paper as paper_mod  # noqa: E402 - after the BLAS setting
from .core.params import ParamError, load_experiment  # noqa: E402
from .process_exit import exit_process  # noqa: E402
from .run_errors import one_line  # noqa: E402


class RunFailed(RuntimeError):
    """A run of `paper` ended early; its directory holds the record (the message says where)."""


class RunRecord:
    """The record of one run in DIR, made before its first trial: params.yaml, summary.json, logs/.

    summary.json says `"running": true` until the run ends; then it holds every completed trial and,
    when the run did not complete, `error` (one line) or `interrupted`. The room for the final
    summary is taken when the run starts and the file stays open until it is written, so a disk
    that fills up or a directory made read-only during the run still gets the record. What the
    run writes on stderr (in-process node logs, the traceback of an error) goes to
    DIR/logs/mems-ilc.log.
    """

    def __init__(self, out: str, config: str, seed: int | None):
        self.out, self.config, self.seed = out, config, seed
        self.logs = os.path.join(out, "logs")
        self.log_path = os.path.join(self.logs, "mems-ilc.log")
        self.summary_path = os.path.join(out, "summary.json")
        self._fd = None

    def create(self, params: dict):
        """The directory (FileExistsError if it exists), params.yaml and the first summary.json."""
        os.makedirs(self.out)
        os.makedirs(self.logs)
        shutil.copyfile(self.config, os.path.join(self.out, "params.yaml"))
        if self.seed is not None:
            with open(os.path.join(self.out, "params.yaml"), "a") as fh:
                fh.write(f"# run with --seed {self.seed}\n")
        with open(self.log_path, "a") as fh:
            fh.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} mems-ilc: {self.config} into {self.out}\n")
        ip = params["ilc_node"]
        self._fd = os.open(self.summary_path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        room = SUMMARY_ROOM + (ip["trials"] + 1) * (TRIAL_ROOM + STAGE_ROOM * ip["n_stages"])
        self._put({"experiment": ip["experiment"], "seed": ip["seed"], "running": True, "trials": []}, room)

    def _put(self, doc: dict, room: int = 0):
        data = (json.dumps(doc, indent=2) + "\n").encode()
        data += b" " * max(0, room - len(data))  # JSON allows the trailing blanks
        view, done = memoryview(data), 0
        while done < len(data):
            done += os.pwrite(self._fd, view[done:], done)
        os.ftruncate(self._fd, len(data))
        os.fsync(self._fd)

    def finish(self, summary: dict):
        try:
            self._put(summary)
        finally:
            os.close(self._fd)
            self._fd = None

    @contextlib.contextmanager
    def stderr_to_log(self):
        """stderr, at fd 2 (rcl's and the in-process nodes' log output) and sys.stderr, into the log."""
        sys.stderr.flush()
        saved = os.dup(2)
        log = open(self.log_path, "a", buffering=1)
        os.dup2(log.fileno(), 2)
        old, sys.stderr = sys.stderr, log
        try:
            yield
        finally:
            sys.stderr = old
            with contextlib.suppress(OSError):
                log.close()
            os.dup2(saved, 2)
            os.close(saved)

    def log_traceback(self):
        """The exception being handled, into the log (a full disk may refuse it: then it is lost)."""
        with contextlib.suppress(OSError), open(self.log_path, "a") as fh:
            traceback.print_exc(file=fh)


# summary.json's room taken at the start: bytes for the head, per trial, per stage of a trial
SUMMARY_ROOM, TRIAL_ROOM, STAGE_ROOM = 4096, 800, 400


class _CoreRun:
    """run_core with the completed trials kept, so a run cut short still has its record."""

    problems = ()

    def __init__(self, params, progress):
        self.params, self.progress, self.trials = params, progress, []

    def run(self) -> dict:
        from .core.runner import run_core
        return run_core(self.params, self.progress, on_trial=self.trials.append)

    def summary(self) -> dict:
        ip = self.params["ilc_node"]
        return {"experiment": ip["experiment"], "seed": ip["seed"], "backend": "core", "trials": list(self.trials),
                "final": dict(self.trials[-1]) if self.trials else None}


class Interrupted(KeyboardInterrupt):
    def __init__(self, signum):
        super().__init__(f"signal {signum}")
        self.signum = signum


def _terminate(signum, _frame):
    raise Interrupted(signum)  # SIGTERM unwinds like Ctrl-C


def _runner(params, backend, processes, out, progress, domain_id=None, record=None, network=False, live_port=None):
    if backend == "core":
        return _CoreRun(params, progress)
    from .graph import GraphRun
    return GraphRun(params, processes=processes, progress=progress, domain_id=domain_id, run_dir=out,
                    record=record, network=network, live_port=live_port)


def _execute(runner, rec: RunRecord) -> tuple[dict, int, str]:
    """Run, then write summary.json whatever happened: (summary, exit code, the one line to show)."""
    summary, signum, error = None, None, None
    with rec.stderr_to_log():
        try:
            summary = runner.run()
        except KeyboardInterrupt as exc:  # graph.GraphInterrupted is one (with .signum)
            signum = getattr(exc, "signum", signal.SIGINT)
        except Exception as exc:  # noqa: BLE001 - every way a run ends gets its record
            error = one_line(exc)
            rec.log_traceback()
    extra = [p for p in runner.problems if p not in (error or "")]
    if summary is None:
        summary = runner.summary()
        if extra:
            error = "; ".join(([error] if error else []) + extra)
    if signum is not None:
        summary["interrupted"], summary["signal"] = True, int(signum)
    if error is not None:
        summary["error"] = error
    n = len(summary["trials"])
    how = error if error is not None else (f"interrupted by signal {int(signum)}" if signum is not None else "")
    try:
        rec.finish(summary)
    except OSError as exc:
        return summary, 1, (f"{how + ' ' if how else ''}after {n} completed trials, but {rec.summary_path} "
                            f"could not be written: {one_line(exc)}")
    if signum is not None:
        return summary, 130, (f"interrupted by signal {int(signum)} after {n} completed trials; "
                              f"{rec.summary_path} holds them" + (f" ({error})" if error else ""))
    if error is not None:
        return summary, 1, f"{error} (after {n} completed trials: {rec.summary_path}; traceback in {rec.log_path})"
    return summary, 0, ""


def _run_one(config: str, seed: int | None, backend: str, processes: bool, out: str, progress=None,
             domain_id: int | None = None, record: bool | None = None, network: bool = False,
             live_port: int | None = None, last: bool = False):
    """One run into the new directory `out`: (summary, exit code, the line to show when it failed).

    last: the process's only run (`mems-ilc run`). What its imports made is then frozen out of the garbage
    collector's sight (gc.freeze: never garbage, and the process ends after the run): exit_process's
    collection, which destroys a node left in a cycle, looks at the run's objects alone (D's graph: 10
    ms, against 25 ms over every object)."""
    params = load_experiment(config, {"seed": seed} if seed is not None else None)
    rec = RunRecord(out, config, seed)
    rec.create(params)
    runner = _runner(params, backend, processes, out, progress, domain_id, record, network, live_port)
    if last:
        gc.freeze()
    return _execute(runner, rec)


def _job(args):
    key, config, seed, backend, processes, out, domain_id, record = args
    t0 = time.perf_counter()
    summary, code, line = _run_one(config, seed, backend, processes, out, None, domain_id, record)
    if code:
        raise RunFailed(f"{key} seed {seed}: {line}")
    return key, seed, summary, time.perf_counter() - t0


def cmd_run(ns) -> int:
    """One run; every way it ends leaves summary.json (see README, How a run ends)."""
    if os.path.lexists(ns.out):
        raise ValueError(f"{ns.out} exists: choose a new --out directory (a run directory is never reused)")

    def progress(line):
        print(line, flush=True)
    old = signal.signal(signal.SIGTERM, _terminate)
    try:
        summary, code, line = _run_one(ns.config, ns.seed, ns.backend, ns.processes, ns.out, progress,
                                       record=False if ns.no_record else None, network=ns.network,
                                       live_port=ns.live, last=True)
    except FileExistsError:
        raise ValueError(f"{ns.out} exists: choose a new --out directory (a run directory is never reused)") from None
    except OSError as exc:
        print(f"mems-ilc: error: cannot make the run directory {ns.out}: {one_line(exc)}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, old)
    if code:
        print(f"mems-ilc: {'' if code == 130 else 'error: '}{line}", file=sys.stderr)
        return code
    print(f"wrote {os.path.join(ns.out, 'summary.json')}  (experiment {summary['experiment']}, "
          f"seed {summary['seed']}, backend {summary['backend']})")
    if os.path.isdir(os.path.join(ns.out, "bag")):
        print(f"bag: {os.path.join(ns.out, 'bag')}  (mems-ilc report {ns.out} draws its figures)")
    return 0


def cmd_key(ns) -> int:
    from .core.auth import create_key_file
    try:
        create_key_file(ns.path)
    except FileExistsError:
        raise ValueError(f"{ns.path} exists: a key file is never overwritten") from None
    print(f"wrote a new key to {ns.path} (mode 0600); give it to every node as auth_key_file")
    return 0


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
            if os.path.lexists(out):
                shutil.rmtree(out)  # `paper` owns its run directories and starts them afresh
            jobs.append((exp.key, os.path.join(cdir, exp.config), s, ns.backend, ns.processes, out,
                         None if ns.backend == "core" else 100 + len(jobs) % 100, False if ns.no_record else None))
    results = {}
    print(f"running experiments A-D, seeds {ns.seeds}, backend {ns.backend}"
          f"{' (processes)' if ns.processes else ''}, {ns.jobs} at a time", flush=True)
    from concurrent.futures import ProcessPoolExecutor  # here: multiprocessing is 60 ms of every command's start

    from .progress import Progress
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool, Progress(len(jobs), "paper") as bar:
        for key, seed, summary, secs in pool.map(_job, jobs):
            f = summary["final"]
            est = f["rms_estimator_um"]
            bar.echo(f"{key} seed {seed}: {len(summary['trials'])} trials, rms10 {f['rms_10hz_um']:.3f}  "
                     f"rms100 {f['rms_100hz_um']:.3f}  max {f['max_abs_100hz_um']:.2f}"
                     f"{'' if est is None else f'  est {est:.3f}'}  ({secs:.1f} s)")
            bar.advance(note=f"{key} seed {seed}")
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
            return run_graph(p, record=False)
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
    from .progress import Progress
    runs = 2 + (5 if ns.kill_each else 0)  # fault-free, faulty, and one per node killed

    with Progress(runs, "faults") as bar:
        res = run_faults(ns.out, seed=ns.seed, kill=None if ns.kill == "none" else ns.kill, kill_each=ns.kill_each,
                         progress=bar.echo, on_run_done=lambda name: bar.advance(note=f"{name} done"))
    print()
    print(res["table"])
    print(f"\nwrote {os.path.join(ns.out, 'faults.md')}")
    return 0 if res["ok"] else 1


def cmd_soak(ns) -> int:
    from .faults import run_soak
    from .progress import Progress
    with Progress(ns.trials, "soak") as bar:
        res = run_soak(ns.trials, ns.seed, progress=bar.echo, on_trial=lambda s: bar.update(min(s["trial"], ns.trials)))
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
    """The paper's identification (section II) with 10 Hz frames only: on the experiment's simulated
    device in-process (core), through the node graph into a bag (graph), or refitted from a bag."""
    from .core import identify as idf
    if ns.from_bag:
        return _identify_from_bag(ns)
    if not ns.config:
        raise ValueError("identify needs CONFIG (or --from-bag RUN_DIR)")
    params = load_experiment(ns.config)
    floats = lambda text: tuple(float(v) for v in text.split(","))  # noqa: E731
    tests = idf.Tests(n_ramps=ns.ramps, order=ns.order, offsets_v=floats(ns.offsets_v),
                      frequencies_hz=floats(ns.frequencies_hz), ramp_s=ns.ramp_s, record_s=ns.record_s,
                      settle_s=ns.settle_s)
    from .progress import Progress
    n_tests = tests.n_ramps + len(tests.offsets_v) * len(tests.frequencies_hz)
    with Progress(n_tests, "identify") as bar:  # one report per test
        def progress(line):
            bar.echo(line, file=sys.stderr)
            bar.advance()
        if ns.backend == "core":
            ident = idf.identify(params, tests, progress=progress)
        else:
            ident = _identify_graph(ns, params, tests, progress)
            if ident is None:
                return 1
    truth = None if ns.attach_key_file else params
    source = f"`mems-ilc identify {ns.config} --backend {ns.backend}`"
    _write_identification(ident, ns.out, ns.model, truth, source, params["stage_node"]["experiment"])
    return 0


def _identify_graph(ns, params, tests, progress):
    """The tests through the node graph into OUT/bag; None (and OUT/identification.json with the
    error and the tests done) when the identification could not finish."""
    from .core import identify as idf
    from .graph import GraphInterrupted
    from .identify_graph import RUN_INFO, identify_graph
    chain = idf.Chain.from_params(params["stage_node"]) if ns.attach_key_file else idf.core_chain(params, tests)
    idf.check_design(tests, chain)  # a refused design: one line, nothing written
    os.makedirs(ns.out, exist_ok=True)
    shutil.copyfile(ns.config, os.path.join(ns.out, "params.yaml"))
    with open(os.path.join(ns.out, RUN_INFO), "w") as fh:
        json.dump({"config": ns.config, "device": "attached" if ns.attach_key_file else "simulated"}, fh)
    try:
        ident, _run = identify_graph(params, tests, ns.out, ns.attach_key_file, progress)
        return ident
    except (idf.IdentifyError, GraphInterrupted, ValueError, OSError, RuntimeError) as exc:
        run = getattr(exc, "run", None)
        done = [{"trial": r.test.trial, "test": r.test.kind, "offset_v": r.test.offset_v,
                 "frequency_hz": r.test.frequency_hz} for r in (run.records if run else [])]
        why = f"interrupted by signal {exc.signum}" if isinstance(exc, GraphInterrupted) else one_line(exc)
        with open(os.path.join(ns.out, "identification.json"), "w") as fh:
            json.dump({"error": why, "tests_done": done, "bag": os.path.join(ns.out, "bag")}, fh, indent=1)
        print(f"mems-ilc: error: identification stopped after {len(done)} tests: {why} "
              f"(bag and tests done in {ns.out})", file=sys.stderr)
        return None


def _identify_from_bag(ns) -> int:
    """Refit from RUN_DIR/bag alone; the true column when the run's device was simulated (its
    experiment file, RUN_DIR/params.yaml, or CONFIG, says the truth)."""
    from .identify_graph import identify_from_bag
    ident, info = identify_from_bag(ns.from_bag)
    truth_file = ns.config or (os.path.join(ns.from_bag, "params.yaml") if info.get("device") == "simulated" else None)
    truth = load_experiment(truth_file) if truth_file else None
    out = ns.out or os.path.join(ns.from_bag, "from_bag")
    _write_identification(ident, out, ns.model, truth, f"`mems-ilc identify --from-bag {ns.from_bag}`",
                          truth["stage_node"]["experiment"] if truth else info.get("config", ns.from_bag))
    return 0


def _write_identification(ident, out, model_path, truth_params, source: str, name: str):
    """model.yaml, identification.md / .json and Figs. 2-4 into out; the table on stdout."""
    from .core import identify as idf
    if truth_params is not None:
        idf.compare(ident, truth_params)
    os.makedirs(out, exist_ok=True)
    model_path = model_path or os.path.join(out, "model.yaml")
    ident.model.write(model_path, f"identified by {source}\n(order {ident.tests.order}, {len(ident.ramps)} ramps, "
                                  f"{len(ident.sines)} sine tests, 10 Hz frames)")
    figs = idf.figures(ident, out, ident.chain.dt, ident.chain.tau)
    table = idf.report_table(ident)
    with open(os.path.join(out, "identification.md"), "w") as fh:
        fh.write(f"# identification of {name}\n\n{table}\n")
    with open(os.path.join(out, "identification.json"), "w") as fh:
        json.dump(idf.summary(ident), fh, indent=1)
    print(table)
    print(f"wrote {model_path}, {', '.join(figs)}")


def _camera_commands(sub):
    """mems-ilc template and calibrate (camera_tools.py): a real camera's template and image scale."""
    from . import camera_tools
    camera_tools.add_commands(sub)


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
    r.add_argument("--live", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                   help="graph: serve the run to Foxglove while it plays, on ws://127.0.0.1:PORT (default 8765)")
    r.add_argument("--no-record", action="store_true", help="graph: leave the trial recorder out")
    r.add_argument("--network", action="store_true",
                   help="graph: discover nodes on the subnet (default: this machine only)")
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
    k = sub.add_parser("key", help="write a new run key file (mode 0600) for nodes started by hand")
    k.add_argument("path")
    k.set_defaults(func=cmd_key)
    idn = sub.add_parser("identify", help="identify the model (pole, g(u)) from 10 Hz frames; write a model file")
    idn.add_argument("config", nargs="?", help="experiment parameter file whose device is identified "
                     "(with --from-bag: whose simulated device is the truth)")
    idn.add_argument("--out", default=None, help="directory for model.yaml, the table and Figs. 2-4 (graph: and "
                     "the bag); --from-bag: default RUN_DIR/from_bag")
    idn.add_argument("--backend", choices=("core", "graph"), default="core",
                     help="core: the simulated device, no ROS; graph: the node graph, every test into OUT/bag")
    idn.add_argument("--attach-key-file", default=None, metavar="KEY",
                     help="graph: play on the stage already running with this run key file (CONFIG its parameters)")
    idn.add_argument("--from-bag", default=None, metavar="RUN_DIR", help="refit from RUN_DIR/bag alone")
    idn.add_argument("--ramps", type=int, default=15, help="gain-curve ramps (the paper: 15)")
    idn.add_argument("--order", type=int, default=6, help="order of the fitted g(u) (the paper: 6)")
    idn.add_argument("--model", default=None, help="where to write the model file (default DIR/model.yaml)")
    from .core.identify import Tests
    idn.add_argument("--offsets-v", default=",".join(map(str, Tests.offsets_v)), help="sine offsets A (V), a,b,..")
    idn.add_argument("--frequencies-hz", default=",".join(map(str, Tests.frequencies_hz)), help="sine frequencies (Hz)")
    idn.add_argument("--ramp-s", type=float, default=Tests.ramp_s, help="length of one ramp (s)")
    idn.add_argument("--record-s", type=float, default=Tests.record_s, help="frames fitted per sine test (s)")
    idn.add_argument("--settle-s", type=float, default=Tests.settle_s, help="start of each sine test left out (s)")
    idn.set_defaults(func=cmd_identify)
    _camera_commands(sub)
    ns = ap.parse_args(argv)
    if getattr(ns, "processes", False) and ns.backend != "graph":
        ap.error("--processes needs --backend graph")
    if ns.cmd == "identify" and ns.from_bag is None and ns.out is None:
        ap.error("identify needs --out DIR (or --from-bag RUN_DIR)")
    if ns.cmd == "identify" and ns.attach_key_file and ns.backend != "graph":
        ap.error("--attach-key-file needs --backend graph")
    if getattr(ns, "live", None) is not None and (ns.backend != "graph" or not 0 < ns.live < 65536):
        ap.error("--live needs --backend graph and a port in 1..65535")
    try:
        return ns.func(ns)
    except (ParamError, ValueError, FileNotFoundError) as exc:
        print(f"mems-ilc: error: {exc}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(f"mems-ilc: error: {exc}", file=sys.stderr)
        return 1


def entry() -> None:
    """The `mems-ilc` command: main(), then exit_process (no fixed teardown wait once all is written)."""
    try:
        code = main()
    except SystemExit as exc:
        code = exc.code
    exit_process(code)


if __name__ == "__main__":
    entry()
