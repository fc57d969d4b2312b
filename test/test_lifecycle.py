"""How a run ends: every way leaves summary.json, a non-zero exit code, one line for the user, and a
closed bag or an error saying it is not; signals; the run directory; the nodes end with mems-ilc."""
import json
import itertools
import os
import re
import signal
import stat
import subprocess
import sys
import time

import psutil
import pytest

from conftest import small_params
from mems_ilc_ros import cli
from mems_ilc_ros import graph
from mems_ilc_ros.graph import GraphError, run_graph

EXE = os.path.join(os.path.dirname(sys.executable), "mems-ilc")


# ---- helpers
def long_config(tmp_path, experiments_dir, trials=400, name="long.yaml"):
    cfg = tmp_path / name
    text = open(os.path.join(experiments_dir, "paper_d_sine4hz_kf_beta.yaml")).read()
    assert "trials: 15" in text
    cfg.write_text(text.replace("trials: 15", f"trials: {trials}"))
    return cfg


def start(cfg, out, *extra, session=False):
    """mems-ilc run as a subprocess; session=True gives it a process group of its own, as a shell does."""
    return subprocess.Popen([EXE, "run", str(cfg), "--out", str(out), *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=session)


def wait_trials(proc, n, timeout=120):
    seen = 0
    end = time.monotonic() + timeout
    while seen < n and time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("trial "):
            seen += 1
    if seen < n and proc.poll() is not None:  # the run ended early: say why
        assert seen == n, f"saw {seen} of {n} trials; rc {proc.returncode}: {proc.stderr.read()[-2000:]}"
    assert seen == n, f"saw {seen} of {n} trials"


def ended(procs, timeout):
    """The processes of procs still running after timeout s (an exited orphan nobody reaps is a zombie: ended)."""
    end = time.monotonic() + timeout
    while True:
        alive = []
        for p in procs:
            try:
                if p.status() != psutil.STATUS_ZOMBIE:
                    alive.append(p)
            except psutil.NoSuchProcess:
                pass
        if not alive or time.monotonic() > end:
            return alive
        time.sleep(0.02)


def finish(proc, timeout=60):
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def summary_of(out):
    return json.loads((out / "summary.json").read_text())


def bag_trials(out):
    """The trials the bag holds whole, read with rosbags' AnyReader (bag.read_bag)."""
    from mems_ilc_ros.bag import read_bag, summary_from_bag
    return [t["trial"] for t in summary_from_bag(read_bag(str(out / "bag")))["trials"]]


def assert_consecutive(summary):
    got = [t["trial"] for t in summary["trials"]]
    assert got == list(range(1, len(got) + 1))
    return got


def one_line_error(err, *words):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("mems-ilc: ")
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


_DOMAINS = itertools.count()


@pytest.fixture(autouse=True)
def own_domain(monkeypatch):
    """Each test's runs on a ROS domain of their own, taken in turn from nine per worker above the suite's
    base (MEMS_ILC_TEST_DOMAIN_BASE + 2..10 on worker 0, + 11..19 on worker 1): a node that one test's
    ending left behind for a moment cannot reach the next test's run, and two suites with bases 20 apart
    never share a domain."""
    worker = int("".join(ch for ch in os.environ.get("PYTEST_XDIST_WORKER", "gw0") if ch.isdigit()) or 0)
    base = int(os.environ.get("MEMS_ILC_TEST_DOMAIN_BASE", "40"))
    monkeypatch.setenv("ROS_DOMAIN_ID", str(base + 2 + 9 * (worker % 2) + next(_DOMAINS) % 9))


def ros_node(name):
    """A node of this test on the run's domain, localhost discovery like mems-ilc's."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    node = Node(name, context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    return ctx, node, ex


def call(ex, client, req, timeout=10.0):
    assert client.wait_for_service(timeout_sec=timeout)
    fut = client.call_async(req)
    ex.spin_until_future_complete(fut, timeout_sec=timeout)
    assert fut.done()
    return fut.result()


# ---- graph errors, OSError, disk full, unwritable directories
def test_a_missing_node_ends_with_a_record_and_one_line(tmp_path, monkeypatch, capfd, experiments_dir):
    monkeypatch.setattr(graph, "GRAPH_NODES", tuple(n for n in graph.GRAPH_NODES if n != "camera_node"))
    monkeypatch.setattr(graph.GraphRun, "STARTUP_TIMEOUT_S", 4.0)
    out = tmp_path / "run"
    cfg = os.path.join(experiments_dir, "paper_d_sine4hz_kf_beta.yaml")
    rc = cli.main(["run", cfg, "--out", str(out)])
    assert rc == 1
    line = one_line_error(capfd.readouterr().err, "camera_node", "traceback in")
    s = summary_of(out)
    assert s["trials"] == [] and "camera_node" in s["error"] and "running" not in s
    assert "error" in line
    log = (out / "logs" / "mems-ilc.log").read_text()
    assert "Traceback" in log and "GraphError" in log


def test_an_oserror_mid_run_keeps_the_completed_trials(tmp_path, monkeypatch, capfd, experiments_dir):
    step = graph.GraphRun._step

    def failing(self, stall):
        if len(self.driver.records) >= 2:
            raise PermissionError(13, "Permission denied", "/lab/daq0")
        return step(self, stall)
    monkeypatch.setattr(graph.GraphRun, "_step", failing)
    out = tmp_path / "run"
    rc = cli.main(["run", str(long_config(tmp_path, experiments_dir, 40)), "--out", str(out)])
    assert rc == 1
    one_line_error(capfd.readouterr().err, "PermissionError", "/lab/daq0", "summary.json")
    s = summary_of(out)
    assert len(assert_consecutive(s)) >= 2 and s["error"].startswith("PermissionError")
    assert bag_trials(out) == [t["trial"] for t in s["trials"]]  # the bag was closed with every trial
    assert "Traceback" in (out / "logs" / "mems-ilc.log").read_text()


def test_the_core_backend_keeps_its_trials_on_an_error(tmp_path, monkeypatch, capfd, experiments_dir):
    from mems_ilc_ros.core import stage_sim
    run = stage_sim.StageSim.run

    def failing(self, u, trial):
        if trial == 4:
            raise OSError(5, "Input/output error")
        return run(self, u, trial)
    monkeypatch.setattr(stage_sim.StageSim, "run", failing)
    out = tmp_path / "run"
    assert cli.main(["run", os.path.join(experiments_dir, "paper_d_sine4hz_kf_beta.yaml"), "--out", str(out),
                     "--backend", "core"]) == 1
    one_line_error(capfd.readouterr().err, "OSError", "after 3 completed trials")
    s = summary_of(out)
    assert assert_consecutive(s) == [1, 2, 3] and s["backend"] == "core"


@pytest.fixture
def mount(tmp_path):
    """mount(dir, options...) as root; everything mounted is unmounted after the test."""
    if os.geteuid() != 0:
        pytest.fail("these tests mount file systems and need root")
    done = []

    def do(target, *args):
        os.makedirs(target, exist_ok=True)
        subprocess.run(["mount", *args, str(target)], check=True)
        done.append(str(target))
    yield do
    for target in reversed(done):
        subprocess.run(["umount", "-l", target], check=False)


@pytest.mark.parametrize("processes", [False, True], ids=["one_process", "processes"])
def test_a_full_disk_ends_with_summary_and_nonzero(tmp_path, experiments_dir, mount, processes):
    disk = tmp_path / "disk"
    mount(disk, "-t", "tmpfs", "-o", "size=640k", "tmpfs")
    out = disk / "run"
    proc = start(long_config(tmp_path, experiments_dir, 40), out, *(["--processes"] if processes else []))
    rc, _stdout, err = finish(proc, timeout=180)
    assert rc == 1
    line = one_line_error(err, "error")
    s = summary_of(out)
    assert "running" not in s and s["error"] in line
    done = assert_consecutive(s)
    assert 1 <= len(done) < 40
    with pytest.raises(Exception):  # noqa: B017 - whatever the reader raises: the bag is not finished
        bag_trials(out)
    assert "not closed and readable" in s["error"]
    if processes:  # the recorder's own process hit the full disk: its log says so
        assert "trial_recorder exited with code" in s["error"]
        assert "No space left" in (out / "logs" / "trial_recorder.log").read_text()
    else:
        assert "No space left" in s["error"]


def test_an_out_directory_that_cannot_be_made(tmp_path, experiments_dir, mount):
    ro = tmp_path / "ro"
    mount(ro, "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs")
    proc = start(os.path.join(experiments_dir, "paper_d_sine4hz_kf_beta.yaml"), ro / "run")
    rc, _out, err = finish(proc)
    assert rc == 1
    one_line_error(err, "cannot make the run directory", "Read-only file system")


def _bind_read_only(mount, path):
    """path becomes read-only for everything opened from now on (files already open stay writable)."""
    mount(path, "--bind", str(path))
    subprocess.run(["mount", "-o", "remount,ro,bind", str(path)], check=True)


def test_a_run_directory_made_read_only_mid_run(tmp_path, experiments_dir, mount):
    out = tmp_path / "run"
    proc = start(long_config(tmp_path, experiments_dir, 6), out)
    wait_trials(proc, 2)
    _bind_read_only(mount, out)
    with pytest.raises(OSError):
        (out / "probe").write_text("x")
    rc, _stdout, err = finish(proc)
    # summary.json was open from the start: the record is whole; the bag could not be finished
    assert rc == 1
    one_line_error(err, "not closed and readable")
    s = summary_of(out)
    assert assert_consecutive(s) == [1, 2, 3, 4, 5, 6] and "not closed and readable" in s["error"]


def test_an_unwritable_bag_directory_with_processes_ends_nonzero(tmp_path, experiments_dir, mount):
    out = tmp_path / "run"
    proc = start(long_config(tmp_path, experiments_dir, 6), out, "--processes")
    wait_trials(proc, 2)
    _bind_read_only(mount, out / "bag")
    rc, _stdout, err = finish(proc)
    assert rc == 1
    one_line_error(err, "error")
    s = summary_of(out)
    assert assert_consecutive(s) == [1, 2, 3, 4, 5, 6]
    assert "trial_recorder exited with code" in s["error"] and "not closed and readable" in s["error"]
    assert "Read-only file system" in (out / "logs" / "trial_recorder.log").read_text()


# ---- ilc/reset and trials lowered at run time
@pytest.mark.parametrize("processes", [False, True], ids=["one_process", "processes"])
def test_ilc_reset_from_another_process_is_refused_and_the_run_goes_on(tmp_path, experiments_dir, processes):
    """A mems-ilc run takes start and reset only from its own driver (tagged ilc/command): a reset over
    the service, from any other process, is refused with the reason and counted; the run goes on."""
    import rclpy
    from std_srvs.srv import Trigger
    out = tmp_path / "run"
    from mems_ilc_ros import wire
    proc = start(long_config(tmp_path, experiments_dir), out, *(["--processes"] if processes else []))
    ctx, node, ex = ros_node("lab_user")
    counted = set()  # the trials whose metrics count the refused call
    wire.subscribe(node, "ilc/metrics", lambda m: counted.add(wire.status_values(m)["trial"]) if wire.status_values(
        m).get("refused_tag_service_call") == "1" else None)
    try:
        wait_trials(proc, 2)
        res = call(ex, node.create_client(Trigger, "ilc/reset"), Trigger.Request())
        assert not res.success and "commands_need_tag" in res.message
        end = time.monotonic() + 60  # it goes on: trials after the call count it (the run may be many
        while len(counted) < 3 and time.monotonic() < end:  # trials further than its printed lines)
            ex.spin_once(timeout_sec=0.05)
        assert len(counted) >= 3, f"trials after the refused call that count it: {counted}"
        proc.send_signal(signal.SIGINT)
        rc, _stdout, err = finish(proc, timeout=60)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert rc == 130, err
    s = summary_of(out)
    done = assert_consecutive(s)
    # the last trial or two may be under way at the signal: not in summary.json (nor in the bag)
    assert min(int(t) for t in counted) in done and "error" not in s
    assert s["refused"]["ilc_tag_service_call"] == 1
    assert bag_trials(out) == done


@pytest.mark.parametrize("processes", [False, True], ids=["one_process", "processes"])
def test_trials_lowered_mid_run_ends_where_ilc_node_ends(tmp_path, experiments_dir, processes):
    import rclpy
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    out = tmp_path / "run"
    proc = start(long_config(tmp_path, experiments_dir), out, *(["--processes"] if processes else []))
    ctx, node, ex = ros_node("lab_user")
    try:
        wait_trials(proc, 2)
        client = node.create_client(SetParameters, "/ilc_node/set_parameters")

        def set_trials(n):
            return call(ex, client, SetParameters.Request(parameters=[Parameter(name="trials", value=ParameterValue(
                type=ParameterType.PARAMETER_INTEGER, integer_value=n))])).results[0]
        target = 6
        res = set_trials(target)
        if not res.successful:  # a fast run may be past trial 6 already: refused with how many are done
            done = int(re.search(r"below the (\d+) trials already done", res.reason).group(1))
            target = done + 4
            res = set_trials(target)
        assert res.successful, res.reason
        rc, stdout, err = finish(proc, timeout=60)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert rc == 0, err
    s = summary_of(out)
    assert assert_consecutive(s) == list(range(1, target + 1)) and "error" not in s
    assert bag_trials(out) == list(range(1, target + 1))
    assert f"trial {target:3d}/{target}" in stdout  # the progress shows the new total


# ---- signals
@pytest.mark.parametrize("delay_s", [0.0, 0.25, 0.5])
def test_ctrl_c_to_the_process_group_of_a_processes_run(tmp_path, experiments_dir, delay_s):
    out = tmp_path / "run"
    proc = start(long_config(tmp_path, experiments_dir), out, "--processes", session=True)
    wait_trials(proc, 2)
    time.sleep(delay_s)  # a kill point inside a trial
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal does: to every process of the group
    rc, _stdout, err = finish(proc, timeout=60)
    assert rc == 130, err
    one_line_error(err, "interrupted by signal 2")
    assert (out / "bag" / "metadata.yaml").exists()
    s = summary_of(out)
    assert s["interrupted"] is True and "error" not in s
    done = assert_consecutive(s)
    assert 2 <= len(done) < 400
    assert bag_trials(out) == done
    for name in ("stage_node", "trial_recorder"):
        assert "stopping: signal 2" in (out / "logs" / f"{name}.log").read_text()


def test_ctrl_c_of_a_core_run(tmp_path, experiments_dir):
    out = tmp_path / "run"
    proc = start(long_config(tmp_path, experiments_dir, 100000), out, "--backend", "core", session=True)
    wait_trials(proc, 3)
    os.killpg(proc.pid, signal.SIGINT)
    rc, _stdout, err = finish(proc)
    assert rc == 130
    one_line_error(err, "interrupted by signal 2")
    s = summary_of(out)
    assert s["interrupted"] is True and len(assert_consecutive(s)) >= 3


def test_sigkill_of_mems_ilc_ends_every_node_it_started(tmp_path, experiments_dir):
    out = tmp_path / "run"
    proc = start(long_config(tmp_path, experiments_dir), out, "--processes", session=True)
    wait_trials(proc, 1)
    children = psutil.Process(proc.pid).children()
    names = sorted(os.path.basename(c.cmdline()[1]) for c in children)
    assert names == ["camera_node", "estimator_node", "ilc_node", "stage_node", "trial_recorder"]
    for c in children:  # a session of its own: a terminal's Ctrl-C reaches mems-ilc alone
        assert os.getsid(c.pid) == c.pid != os.getsid(proc.pid)
    for c in children:  # discovery on this machine only, unless --network
        assert c.environ()["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
        assert c.environ()["ROS_DOMAIN_ID"] == os.environ["ROS_DOMAIN_ID"]
    proc.kill()
    t0 = time.monotonic()
    alive = ended(children, 2.0)
    took = time.monotonic() - t0
    for c in alive:
        c.kill()
    proc.wait()
    assert not alive, f"still running {took:.1f} s after SIGKILL of mems-ilc: {alive}"
    for name in names:  # each took its clean shut-down path (the death signal, or the parent watch if
        log = (out / "logs" / f"{name}.log").read_text()  # first) knowing that mems-ilc had died
        assert re.search(r"stopping: parent process \d+ exited$", log, re.M), log
    assert (out / "bag" / "metadata.yaml").exists()  # the recorder closed its bag


NODE = """
import ctypes, json, os, sys
from rclpy.node import Node
from mems_ilc_ros import node_common
if {no_prctl}:
    node_common._die_with_parent = lambda parent: os.getppid() == parent
def death_signal():  # prctl(PR_GET_PDEATHSIG): what the kernel sends this process when its parent dies
    sig = ctypes.c_int(-1)
    ctypes.CDLL(None).prctl(2, ctypes.byref(sig), 0, 0, 0)
    return sig.value
class Probe(Node):
    def __init__(self):
        super().__init__("probe")
        open({ready!r}, "w").close()
    def safe_stop(self, ack_timeout_s):
        open({stopped!r}, "w").write(json.dumps([self.context.ok(), ack_timeout_s, death_signal()]))
sys.exit(node_common.run_node(Probe))
"""
PARENT = """
import os, subprocess, sys, time
p = subprocess.Popen([sys.executable, "-c", {code!r}], env=dict(os.environ, MEMS_ILC_PARENT_PID=str(os.getpid())),
                     start_new_session=True)
print(p.pid, flush=True)
time.sleep(600)
"""


@pytest.mark.parametrize("how", ["pdeathsig", "parent_watch", "sigterm"])
def test_a_node_stops_safely_when_its_parent_is_killed(tmp_path, how):
    """Its safe stop runs with rclpy up; with mems-ilc dead, the waits for acknowledgements are short
    (the dead process's readers never acknowledge), after a plain SIGTERM the usual FLUSH_S."""
    from mems_ilc_ros.node_common import FLUSH_S, ORPHAN_FLUSH_S
    ready, stopped = str(tmp_path / "ready"), str(tmp_path / "stopped")
    code = NODE.format(no_prctl=how == "parent_watch", ready=ready, stopped=stopped)
    parent = subprocess.Popen([sys.executable, "-c", PARENT.format(code=code)], stdout=subprocess.PIPE, text=True)
    child = psutil.Process(int(parent.stdout.readline()))
    end = time.monotonic() + 30
    while not os.path.exists(ready) and time.monotonic() < end:
        time.sleep(0.05)
    assert os.path.exists(ready)
    if how == "sigterm":
        child.terminate()
        alive = ended([child], 2.0)
        parent.kill()
    else:
        parent.kill()
        alive = ended([child], 2.0)
    parent.wait()
    for c in alive:
        c.kill()
    assert not alive
    ok, ack_timeout_s, death_signal = json.loads(open(stopped).read())
    assert ok is True  # safe_stop ran with rclpy still up (it can still publish)
    # the kernel's death signal is set (the parent watch alone would also give the short wait)
    assert death_signal == (0 if how == "parent_watch" else int(signal.SIGRTMIN))
    assert ack_timeout_s == pytest.approx(FLUSH_S if how == "sigterm" else ORPHAN_FLUSH_S, abs=0.02)


# ---- files
@pytest.mark.parametrize("backend", ["core", "graph"])
def test_an_existing_run_directory_is_refused(tmp_path, experiments_dir, backend, capfd):
    out = tmp_path / "old"
    out.mkdir()
    (out / "summary.json").write_text('{"old": true}')
    rc = cli.main(["run", os.path.join(experiments_dir, "paper_d_sine4hz_kf_beta.yaml"), "--out", str(out),
                   "--backend", backend])
    assert rc == 2
    one_line_error(capfd.readouterr().err, "exists")
    assert (out / "summary.json").read_text() == '{"old": true}' and sorted(os.listdir(out)) == ["summary.json"]


def test_summary_json_says_running_until_the_run_ends(tmp_path, experiments_dir):
    out = tmp_path / "run"
    proc = start(long_config(tmp_path, experiments_dir, 40), out, "--backend", "core")
    wait_trials(proc, 1)
    first = summary_of(out)  # the room taken at the start is blanks after the JSON
    assert first["running"] is True and first["trials"] == []
    assert finish(proc)[0] == 0
    s = summary_of(out)
    assert "running" not in s and len(s["trials"]) == 40
    assert (out / "summary.json").read_bytes().endswith(b"}\n")


def test_key_command_writes_a_new_key_file(tmp_path, capfd):
    from mems_ilc_ros.core.auth import load_key
    path = tmp_path / "lab.key"
    assert cli.main(["key", str(path)]) == 0
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600 and len(load_key(str(path))) == 32
    before = path.read_text()
    assert cli.main(["key", str(path)]) == 2
    one_line_error(capfd.readouterr().err, "exists")
    assert path.read_text() == before


# ---- discovery range
@pytest.mark.parametrize("network,expected", [(False, "LOCALHOST"), (True, "SUBNET")])
def test_discovery_range_of_an_in_process_run(tmp_path, monkeypatch, network, expected):
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SYSTEM_DEFAULT")
    seen = set()
    run_graph(small_params(trials=1), run_dir=str(tmp_path), record=False, network=network,
              on_spin=lambda _h: seen.add(os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]))
    assert seen == {expected}
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"  # put back after the run


def test_graph_run_parts_and_a_second_close(tmp_path):
    run = graph.GraphRun(small_params(trials=2), run_dir=str(tmp_path), record=True)
    run.start()
    try:
        assert run.summary()["trials"] == []
        s = run.play()
    finally:
        problems = run.close()
    assert problems == [] and run.close() == [] and [t["trial"] for t in s["trials"]] == [1, 2]
    assert bag_trials(tmp_path) == [1, 2]


def test_a_bag_that_is_not_closed_is_a_graph_error(tmp_path, monkeypatch):
    from mems_ilc_ros.trial_recorder import TrialRecorder
    monkeypatch.setattr(TrialRecorder, "close", lambda self: None)  # the bag is never finished
    with pytest.raises(GraphError, match="not closed and readable"):
        run_graph(small_params(trials=1), run_dir=str(tmp_path), record=True)
