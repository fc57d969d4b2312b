"""The whole graph: same seed, same numbers as the core; a missing node is named, not waited for."""
import os
import time

import pytest

from conftest import small_params
from mems_ilc_ros.core.runner import run_core
from mems_ilc_ros.core.params import load_experiment
from mems_ilc_ros.graph import GraphError, run_graph
from mems_ilc_ros.paper import EXPERIMENTS, config_dir

FIELDS = ("rms_10hz_um", "rms_100hz_um", "max_abs_100hz_um", "rms_estimator_um", "beta", "attempts",
          "interlock_clipped")


def assert_same(core, graph, tol=1e-9):
    assert len(core["trials"]) == len(graph["trials"])
    for a, b in zip(core["trials"], graph["trials"]):
        assert a["trial"] == b["trial"]
        assert a["learning"] == b["learning"]
        for f in FIELDS:
            if a[f] is None:
                assert b[f] is None, (a["trial"], f)
            else:
                assert abs(a[f] - b[f]) <= tol, (a["trial"], f, a[f], b[f])
        assert ("stages" in a) == ("stages" in b)
        for i, (sa, sb) in enumerate(zip(a.get("stages", []), b.get("stages", []), strict=True)):
            for f in sa:
                if sa[f] is None:
                    assert sb[f] is None, (a["trial"], i, f)
                else:
                    assert abs(sa[f] - sb[f]) <= tol, (a["trial"], i, f, sa[f], sb[f])


@pytest.mark.parametrize("exp", EXPERIMENTS, ids=[e.key for e in EXPERIMENTS])
def test_graph_equals_core_for_the_paper_experiments(exp, experiments_dir, tmp_path):
    path = os.path.join(experiments_dir, exp.config)
    params = load_experiment(path, {"seed": 1})
    assert_same(run_core(params), run_graph(params, run_dir=str(tmp_path)))


@pytest.mark.parametrize("exp", EXPERIMENTS, ids=[e.key for e in EXPERIMENTS])
def test_graph_in_processes_equals_core_for_the_paper_experiments(exp, experiments_dir, tmp_path):
    path = os.path.join(experiments_dir, exp.config)
    params = load_experiment(path, {"seed": 2})
    g = run_graph(params, processes=True, run_dir=str(tmp_path), record=False)
    assert g["processes"] is True
    assert_same(run_core(params), g)


def test_graph_in_processes_equals_core(tmp_path):
    p = small_params(mode="estimator", trials=3, seed=4)
    g = run_graph(p, processes=True, run_dir=str(tmp_path))
    assert g["processes"] is True
    assert_same(run_core(p), g)
    assert (tmp_path / "logs" / "stage_node.log").exists()


def test_array_of_stages_through_the_graph(tmp_path):
    from test_arrays import array_params
    from mems_ilc_ros.arrays import noise_off, per_stage, single_stage
    p = noise_off(array_params(n=3, trials=2))
    g = run_graph(p, run_dir=str(tmp_path / "array"))
    assert len(g["final"]["stages"]) == 3
    assert_same(run_core(p), g)
    # the report of an array: every device from the bag alone, equal to the live run
    from mems_ilc_ros.report import report
    rep = report(str(tmp_path / "array"))
    for i in range(3):
        for a, b in zip(per_stage(g, i), per_stage(rep, i), strict=True):
            assert all(abs(a[k] - b[k]) <= 1e-9 for k in a), (i, a, b)
    assert (tmp_path / "array" / "report" / "array_error.png").exists()
    assert "each device" in (tmp_path / "array" / "report" / "table.md").read_text()
    # device 2 alone (first_stage_index 2) through the graph is device 2 of the array
    alone = run_graph(single_stage(p, 2), run_dir=str(tmp_path / "alone"), record=False)
    for a, b in zip(per_stage(g, 2), per_stage(alone, 0), strict=True):
        assert all(abs(a[k] - b[k]) <= 1e-6 for k in a), (a, b)


def test_missing_node_is_named(tmp_path, monkeypatch):
    import mems_ilc_ros.graph as graph
    p = small_params(trials=1)
    monkeypatch.setattr(graph, "GRAPH_NODES", tuple(n for n in graph.GRAPH_NODES if n != "camera_node"))
    t0 = time.monotonic()
    with pytest.raises(GraphError, match="camera_node"):
        run_graph(p, processes=True, run_dir=str(tmp_path), startup_timeout_s=8.0)
    assert time.monotonic() - t0 < 40



@pytest.mark.parametrize("name", ["beyond_d_sine4hz_kf_betau", "beyond_d_sine4hz_kf_betau_noilc",
                                  "beyond_d_sine4hz_kf_qilc"])
def test_graph_equals_core_beyond_the_paper(name, experiments_dir, tmp_path):
    path = os.path.join(experiments_dir, name + ".yaml")
    params = load_experiment(path, {"seed": 0})
    params["ilc_node"]["trials"] = 6
    assert_same(run_core(params), run_graph(params, run_dir=str(tmp_path), record=False))


def test_either_executor_gives_the_core_numbers(tmp_path):
    """The events executor (the default) and the single-threaded one run the same trials, bit for bit,
    and both agree with the core."""
    p = small_params(mode="estimator", trials=3, seed=5)
    runs = [run_graph(p, run_dir=str(tmp_path / kind), record=False, executor=kind) for kind in ("events", "single")]
    assert_same(runs[0], runs[1], tol=0.0)
    assert_same(run_core(p), runs[0])


def test_an_unknown_executor_is_refused_by_name():
    from mems_ilc_ros.node_common import make_executor
    with pytest.raises(ValueError, match="'multi'.*events, single"):
        run_graph(small_params(), executor="multi")
    with pytest.raises(ValueError, match="'multi'"):
        make_executor(None, "multi")


def test_a_long_trial_reports_its_progress_while_it_plays(tmp_path, monkeypatch):
    """Trials of LONG_TRIAL_S or more print how much of them is simulated, every PROGRESS_EVERY_S of wall time."""
    import re
    from mems_ilc_ros import graph
    monkeypatch.setattr(graph, "PROGRESS_EVERY_S", 0.2)
    p = small_params(mode="estimator", trials=1, seed=3, duration_s=graph.LONG_TRIAL_S)
    lines = []
    run_graph(p, run_dir=str(tmp_path), record=False, progress=lines.append)
    done = [float(m.group(1)) for m in (re.match(r"trial +1/1 +(\d+) of 30 s simulated", x) for x in lines) if m]
    assert done, lines
    assert done == sorted(done) and 0.0 <= done[0] and done[-1] <= graph.LONG_TRIAL_S
    assert any(x.startswith("trial   1/1  rms10") for x in lines), lines  # the trial's own line follows


def test_mems_ilc_runs_on_one_blas_thread_unless_told_otherwise():
    import subprocess
    import sys
    code = "import mems_ilc_ros.cli, numpy, os; print(os.environ['OPENBLAS_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    assert subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout.strip() == "1"
    assert subprocess.run([sys.executable, "-c", code], env=dict(env, OPENBLAS_NUM_THREADS="3"), capture_output=True,
                          text=True, check=True).stdout.strip() == "3"


def test_a_run_starts_once_every_endpoint_of_its_nodes_has_matched(tmp_path):
    """The driver's start-up check: every node's match report (its /diagnostics) is in, and every
    writer of the graph has matched every reader of its topic among the nodes, and back."""
    from mems_ilc_ros import wire
    from mems_ilc_ros.graph import GraphRun
    run = GraphRun(small_params(trials=1), processes=True, run_dir=str(tmp_path))
    try:
        run.start()
        d = run.driver
        assert set(d.match_reports) == set(run.names) and d.unmatched() == []
        R, W = wire.MATCH_READERS, wire.MATCH_WRITERS
        # camera/measurement: to estimator_node, ilc_node and the recorder; each of them has the camera
        assert d.match_reports["camera_node"][R + "camera/measurement"] >= 3
        for node in ("estimator_node", "ilc_node", "trial_recorder"):
            assert d.match_reports[node][W + "camera/measurement"] >= 1
        assert d.match_reports["stage_node"][R + "stage/trial_done"] >= 3
    finally:
        run.close()


def test_a_trial_in_the_bag_but_not_at_the_driver_is_taken_from_the_bag_with_its_tag(tmp_path):
    """A trial's metrics that went out as the run was stopped can reach the recorder and not the driver:
    summary.json then takes them from the bag, as the bag holds them (never a peer's untagged ones)."""
    from rclpy.serialization import serialize_message
    from mems_ilc_ros import wire
    from mems_ilc_ros.graph import GraphRun
    run = GraphRun(small_params(trials=2), run_dir=str(tmp_path))
    summary = run.run()
    saved = run.driver.records.pop(2)
    run._check_bag()
    assert run.driver.records[2] == saved == summary["trials"][1] and run.problems == []
    forged = dict(saved, trial=3)
    run._take_from_bag([serialize_message(wire.metrics_msg(run.driver.run, forged))])  # untagged
    run._take_from_bag([serialize_message(wire.metrics_msg(run.driver.run, forged, key=b"k" * 32))])
    assert sorted(run.driver.records) == [1, 2]
    run._take_from_bag([serialize_message(wire.metrics_msg(run.driver.run, forged, key=run.key))])
    assert sorted(run.driver.records) == [1, 2, 3]  # the same message with the run's tag is taken


def test_endpoints_still_unmatched_after_the_bound_start_the_run_without_matched(tmp_path, monkeypatch):
    """A match that never completes does not stop the run: after MATCH_WAIT_S it starts with a note,
    and its start does not say matched=1 (the stage waits for its readers itself)."""
    from mems_ilc_ros.graph import Driver, GraphRun
    monkeypatch.setattr(GraphRun, "MATCH_WAIT_S", 0.5)
    monkeypatch.setattr(Driver, "unmatched", lambda self: ["x: a writer has matched 0 of 1 readers"])
    run = GraphRun(small_params(trials=2), run_dir=str(tmp_path), record=False)
    summary = run.run()
    assert len(summary["trials"]) == 2 and any("unmatched after 0 s" in n or "unmatched after 1 s" in n
                                               for n in run.driver.notes)
    assert summary["wall_s"]["to_first_play"] > 0.25  # the stage's own 0.3 s wait, without matched=1


@pytest.mark.parametrize("kind", ["events", "single"])
def test_a_slice_of_spinning_ends_while_callbacks_keep_coming(kind):
    """SliceSpinner runs many callbacks in one call and returns after about its period even when the
    executor is never idle (rclpy's EventsExecutor, given only a timeout, would spin on)."""
    import threading
    import time

    import rclpy
    from rclpy.context import Context
    from mems_ilc_ros.node_common import SliceSpinner, make_executor

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("slice_test", context=ctx)
        executor = make_executor(ctx, kind)
        executor.add_node(node)
        from std_msgs.msg import Empty
        ticks = []
        pub = node.create_publisher(Empty, "slice_test", 10)

        def echo(_msg):   # each message sends the next: always something to do
            ticks.append(time.monotonic())
            pub.publish(Empty())
        node.create_subscription(Empty, "slice_test", echo, 10)
        end = time.monotonic() + 5.0
        while pub.get_subscription_count() < 1 and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
        pub.publish(Empty())
        slices = SliceSpinner(node, executor, 0.02)
        done = []

        def five():
            for _ in range(5):
                slices.spin()
            done.append(time.monotonic())
        t0 = time.monotonic()
        worker = threading.Thread(target=five, daemon=True)
        worker.start()
        worker.join(5.0)
        assert done, "5 slices of 20 ms did not end within 5 s"
        assert done[0] - t0 < 1.0, f"5 slices of 20 ms took {done[0] - t0:.2f} s"
        slices.destroy()
        assert len(ticks) > 10     # many callbacks per call, not one
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_the_one_process_graph_makes_its_nodes_in_create_order_and_keeps_the_recorder_last(monkeypatch):
    """In CREATE_ORDER (the readers of what the start waits on first: every reader of stage/status
    before stage_node, the recorder first of all), while GraphRun.nodes keeps the names' order, the
    recorder last (destroyed last, it closes the bag)."""
    from mems_ilc_ros import wire
    from mems_ilc_ros.core.params import NODES
    from mems_ilc_ros.graph import CREATE_ORDER, GraphRun
    assert sorted(CREATE_ORDER) == sorted(NODES) and CREATE_ORDER[0] == "trial_recorder"
    readers = [n for n in wire.TOPICS["stage/status"].subscribers if n in NODES]
    assert readers and all(CREATE_ORDER.index(n) < CREATE_ORDER.index("stage_node") for n in readers)
    made = []

    class Fake:
        def __init__(self, context=None):
            made.append(self.name)

        def get_name(self):
            return self.name
    for module, cls, name in (("stage_node", "StageNode", "stage_node"), ("camera_node", "CameraNode", "camera_node"),
                              ("estimator_node", "EstimatorNode", "estimator_node"),
                              ("ilc_node", "IlcNode", "ilc_node"), ("trial_recorder", "TrialRecorder", "trial_recorder")):
        monkeypatch.setattr(f"mems_ilc_ros.{module}.{cls}", type(cls, (Fake,), {"name": name}))
    g = GraphRun(small_params(), record=True)
    g._create_nodes()
    assert made == list(CREATE_ORDER)
    assert [n.get_name() for n in g.nodes] == list(g.names) and g.nodes[-1].get_name() == "trial_recorder"


def test_a_node_that_fails_to_start_leaves_the_ones_made_before_it_to_be_destroyed(tmp_path):
    """stage_node refuses an unknown driver after the recorder and ilc_node were made: GraphRun.close
    destroys them (the recorder closes its bag), nothing of the run is left behind."""
    from mems_ilc_ros.core.params import ParamError
    from mems_ilc_ros.graph import GraphRun
    g = GraphRun(small_params(stage_node__driver="no_such_daq"), run_dir=str(tmp_path), record=True)
    with pytest.raises(ParamError, match="unknown driver 'no_such_daq'"):
        g.start()
    assert [n.get_name() for n in g.nodes] == ["ilc_node", "trial_recorder"]
    assert g.close() == []
    assert (tmp_path / "bag" / "metadata.yaml").exists()  # closed: rosbag2 writes it at the end


@pytest.mark.parametrize("name", sorted(f for f in os.listdir(config_dir()) if f.endswith(".yaml")))
def test_the_runs_parameter_file_is_yaml_safe_dumps_text(name, experiments_dir, tmp_path):
    """graph_params.yaml, written with libyaml's emitter, holds PyYAML's safe_dump text of the same
    document, byte for byte, for every shipped experiment, and reads back as the run's parameters."""
    import yaml
    from mems_ilc_ros.graph import NODES, write_param_file
    params = load_experiment(os.path.join(experiments_dir, name), {"seed": 3})
    text = open(write_param_file(params, str(tmp_path / "graph_params.yaml"))).read()
    doc = {f"/**/{n}": {"ros__parameters": dict(params[n], use_sim_time=n != "stage_node")} for n in NODES}
    header, body = text.split("\n", 1)
    assert header.startswith("# Effective parameters") and body == yaml.safe_dump(doc, sort_keys=False)
    assert yaml.safe_load(body)["/**/ilc_node"]["ros__parameters"] == dict(params["ilc_node"], use_sim_time=True)
