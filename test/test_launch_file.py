"""launch/experiment.launch.xml and its reader (mems_ilc_ros/launch_file.py).

`ros2 launch` is not installed here; these tests read the shipped file with the package's reader,
check every node, namespace and parameter it yields, refuse what the reader does not support, and
start the node processes it names to see that each accepts its command line.
"""
import os
import shutil
import signal
import subprocess
import time
import xml.dom.minidom
import xml.etree.ElementTree as ET

import pytest
import yaml

from mems_ilc_ros import launch_file
from mems_ilc_ros.paper import config_dir
from mems_ilc_ros.launch_file import LaunchError, processes

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAUNCH = os.path.join(REPO, "launch", "experiment.launch.xml")
EXPERIMENTS = os.path.join(REPO, "config", "experiments")
NODES = ["stage_node", "camera_node", "estimator_node", "ilc_node", "trial_recorder"]


@pytest.fixture(autouse=True)
def _source_tree_share(monkeypatch):
    """No ament index: $(find-pkg-share mems_ilc_ros) is this source tree (the editable install)."""
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)


def _write(tmp_path, body, name="t.launch.xml"):
    p = tmp_path / name
    p.write_text(body)
    return str(p)


def test_the_launch_file_is_well_formed_xml():
    ET.parse(LAUNCH)  # expat, as launch_xml uses
    doc = xml.dom.minidom.parse(LAUNCH)
    assert doc.documentElement.tagName == "launch"
    if shutil.which("xmllint"):
        subprocess.run(["xmllint", "--noout", LAUNCH], check=True)


def test_defaults_start_every_node_of_experiment_d_without_a_namespace():
    procs = processes(LAUNCH, {})
    assert [p.name for p in procs] == NODES
    d = os.path.join(EXPERIMENTS, "paper_d_sine4hz_kf_beta.yaml")
    for p in procs:
        assert p.package == "mems_ilc_ros" and p.executable == p.name
        assert os.access(p.path, os.X_OK) and os.path.basename(p.path) == p.name
        assert p.namespace == "" and p.fqn == "/" + p.name
        assert p.params_files == [d]
        # launch_ros's order: executable, --ros-args, the node name, the parameter sources as written
        sim = "true" if p.name != "stage_node" else "false"
        expected = [p.path, "--ros-args", "-r", f"__node:={p.name}", "--params-file", d, "-p", f"use_sim_time:={sim}"]
        if p.name == "ilc_node":
            expected += ["-p", "autostart:=false"]
        assert p.argv == expected
    sim = {p.name: p.params["use_sim_time"] for p in procs}
    assert sim == {"stage_node": False, "camera_node": True, "estimator_node": True, "ilc_node": True,
                   "trial_recorder": True}  # stage_node publishes /clock
    ilc = procs[3]
    assert ilc.params["autostart"] is False
    assert all("autostart" not in p.params for p in procs if p.name != "ilc_node")


def test_namespace_record_start_and_experiment_arguments():
    procs = processes(LAUNCH, {"namespace": "lab1", "record": "false", "start": "true",
                               "experiment": "paper_a_halfsine_10hz"})
    assert [p.name for p in procs] == NODES[:4]  # record:=false leaves the recorder out
    for p in procs:
        assert p.namespace == "/lab1" and p.fqn == "/lab1/" + p.name
        assert p.argv[-2:] == ["-r", "__ns:=/lab1"]  # last, as launch_ros appends it
        assert p.params_files == [os.path.join(EXPERIMENTS, "paper_a_halfsine_10hz.yaml")]
    assert procs[3].params["autostart"] is True and "autostart:=true" in procs[3].argv
    nested = processes(LAUNCH, {"namespace": "/site2/lab1"})
    assert {p.namespace for p in nested} == {"/site2/lab1"}
    assert processes(LAUNCH, {"namespace": "/"})[0].namespace == ""  # '/' is the root: no remap


def test_bool_arguments_may_be_given_as_python_bools():
    assert [p.name for p in processes(LAUNCH, {"record": False, "start": True})] == NODES[:4]


@pytest.mark.parametrize("name", sorted(f[:-5] for f in os.listdir(EXPERIMENTS) if f.endswith(".yaml")))
def test_every_shipped_experiment_resolves(name):
    procs = processes(LAUNCH, {"experiment": name})
    path = os.path.join(EXPERIMENTS, name + ".yaml")
    assert all(p.params_files == [path] for p in procs)
    with open(path) as fh:
        assert yaml.safe_load(fh)["/**"]["ros__parameters"]["experiment"] == name


def test_params_file_overrides_the_experiment(tmp_path):
    f = tmp_path / "graph_params.yaml"
    f.write_text("/**:\n  ros__parameters: {seed: 3}\n")
    procs = processes(LAUNCH, {"params_file": str(f), "experiment": "does_not_matter"})
    assert all(p.params_files == [str(f)] for p in procs)


def test_graph_processes_runs_the_package_launch_file_with_a_runs_parameter_file(tmp_path):
    f = tmp_path / "graph_params.yaml"
    f.write_text("/**:\n  ros__parameters: {seed: 3}\n")
    procs = launch_file.graph_processes(str(f), record=True)
    assert list(procs) == NODES
    assert all(p.params_files == [str(f)] and p.namespace == "" for p in procs.values())
    assert procs["ilc_node"].params["autostart"] is False
    assert list(launch_file.graph_processes(str(f), record=False, namespace="lab2")) == NODES[:4]
    assert launch_file.graph_processes(str(f), record=False, namespace="lab2")["stage_node"].fqn == "/lab2/stage_node"


def test_find_pkg_share_uses_the_ament_index_when_the_package_is_in_it(tmp_path, monkeypatch):
    prefix = tmp_path / "install"
    (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (prefix / "share" / "ament_index" / "resource_index" / "packages" / "mems_ilc_ros").write_text("")
    share = prefix / "share" / "mems_ilc_ros"
    shutil.copytree(os.path.join(REPO, "launch"), share / "launch")
    shutil.copytree(EXPERIMENTS, share / "config" / "experiments")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    assert launch_file.default_launch_file() == str(share / "launch" / "experiment.launch.xml")
    procs = processes(launch_file.default_launch_file(), {"experiment": "paper_c_sine4hz_kf"})
    assert procs[0].params_files == [str(share / "config" / "experiments" / "paper_c_sine4hz_kf.yaml")]


# ---------------------------------------------------------------- what is refused

@pytest.mark.parametrize("args, match", [
    ({"namepsace": "lab1"}, r"unknown launch argument\(s\) namepsace \(declared: experiment, params_file"),
    ({"record": "yes"}, r"record:='yes' is not one of true, false"),
    ({"start": "1"}, r"start:='1' is not one of true, false"),
    ({"experiment": "paper_e"}, r"parameter file .*paper_e\.yaml does not exist \(there: .*paper_d_sine4hz_kf_beta"),
    ({"namespace": "lab 1"}, r"invalid namespace '/lab 1'"),
    ({"namespace": "1lab"}, r"invalid namespace '/1lab'.*starts with a number"),
    ({"record": 1}, r"record:= must be a string"),
])
def test_bad_arguments_are_refused_with_a_clear_error(args, match):
    with pytest.raises(LaunchError, match=match) as err:
        processes(LAUNCH, args)
    assert "\n" not in str(err.value)


NODE = '<node pkg="mems_ilc_ros" exec="stage_node" name="stage_node"/>'


@pytest.mark.parametrize("body, match", [
    (f'<launch><include file="x.launch.xml"/>{NODE}</launch>', r"child <include> is not supported"),
    (f'<launch><group><executable cmd="ls"/></group>{NODE}</launch>', r"child <executable> is not supported"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node" output="screen"/></launch>',
     r"<node>: attribute\(s\) output not supported"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"><remap from="a" to="b"/></node></launch>',
     r"child <remap> is not supported here \(allowed: param\)"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"><param name="x" value="$(env HOME)"/></node></launch>',
     r"substitution \$\(env \.\.\.\) is not supported \(only var, find-pkg-share\)"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"><param name="x" value="$(var nope)"/></node></launch>',
     r"launch configuration 'nope' is not set"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"><param name="x" value="$(var nope"/></node></launch>',
     r"unclosed substitution"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"><param name="x" value=""/></node></launch>',
     r"value '' must be a bool, number or string"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"><param name="x" value="d: run"/></node></launch>',
     r"value 'd: run' must be a bool, number or string"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"><param name="x"/></node></launch>',
     r"needs from=, or name= and value="),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"><param from="/nonexistent.yaml" name="x"/></node>'
     '</launch>', r"mutually exclusive"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node" if="maybe"/></launch>',
     r"condition 'maybe' is neither true/1 nor false/0"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node" name="bad-name"/></launch>', r"invalid node name 'bad-name'"),
    ('<launch><node pkg="mems_ilc_ros" exec="no_such_node"/></launch>', r"executable 'no_such_node' of package"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"><param name="a" value="$(find-pkg-share no_such_pkg)"/>'
     '</node></launch>', r"package 'no_such_pkg' not found in the ament index"),
    ('<launch><node pkg="no_such_pkg" exec="x"/></launch>', r"executable 'x' of package 'no_such_pkg' not found"),
    (f'<launch>{NODE}{NODE}</launch>', r"more than one node named /stage_node"),
    ('<launch><arg name="x"/></launch>', r"required launch argument x:= was not given"),
    ('<launch><node pkg="mems_ilc_ros"/></launch>', r"attribute 'exec' is required"),
    ('<launch version="0.1"/>', r"<launch>: attribute\(s\) version not supported"),
    (f'<launch><group scoped="false">{NODE}</group></launch>', r"<group>: attribute\(s\) scoped not supported"),
    ('<robot/>', r"the root must be <launch>, not <robot>"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node"></launch>', r"not well-formed XML"),
    ('<launch>stray text</launch>', r"unexpected text 'stray text'"),
    (f'<launch>{NODE} stray</launch>', r"<launch>: unexpected text 'stray'"),
    ('<launch><node pkg="mems_ilc_ros" exec="stage_node" name="a" if="false"><parm name="x" value="1"/></node>'
     '</launch>', r"child <parm> is not supported here \(allowed: param\)"),  # even where a condition is false
])
def test_anything_outside_the_subset_is_refused_naming_it(tmp_path, body, match):
    with pytest.raises(LaunchError, match=match) as err:
        processes(_write(tmp_path, body), {})
    assert "\n" not in str(err.value)


def test_a_missing_launch_file_is_named(tmp_path):
    with pytest.raises(LaunchError, match=r"launch file .*nope\.launch\.xml not found"):
        processes(str(tmp_path / "nope.launch.xml"), {})


def test_scoped_groups_lets_conditions_and_nested_namespaces(tmp_path):
    body = """<launch>
      <arg name="ns" default="cell"/>
      <arg name="two" default="false"/>
      <let name="gain" value="0.5"/>
      <group>
        <push-ros-namespace namespace="$(var ns)"/>
        <let name="gain" value="0.25"/>
        <group>
          <push-ros-namespace namespace="left"/>
          <node pkg="mems_ilc_ros" exec="stage_node" name="stage_node">
            <param name="true_gain" value="$(var gain)"/>
            <param name="experiment" value="'0.25'"/>
          </node>
        </group>
        <node pkg="mems_ilc_ros" exec="stage_node" name="stage_node" namespace="/abs" unless="$(var two)"/>
        <node pkg="mems_ilc_ros" exec="camera_node" name="camera_node" if="$(var two)"/>
      </group>
      <node pkg="mems_ilc_ros" exec="ilc_node" name="ilc_node" namespace="rel">
        <param name="true_gain" value="$(var gain)"/>
        <param name="trials" value="15"/>
      </node>
    </launch>"""
    path = _write(tmp_path, body)
    procs = processes(path, {})
    assert [p.fqn for p in procs] == ["/cell/left/stage_node", "/abs/stage_node", "/rel/ilc_node"]
    assert procs[0].params == {"true_gain": 0.25, "experiment": "0.25"}  # YAML-quoted: stays a string
    assert procs[0].argv[-6:] == ["-p", "true_gain:=0.25", "-p", "experiment:='0.25'", "-r", "__ns:=/cell/left"]
    assert procs[2].params == {"true_gain": 0.5, "trials": 15}  # the group's let did not leak out
    assert [p.fqn for p in processes(path, {"two": "true", "ns": "/x"})] == ["/x/left/stage_node",
                                                                            "/x/camera_node", "/rel/ilc_node"]


@pytest.mark.parametrize("text, typed, arg", [
    ("true", True, "true"), ("False", False, "false"), ("15", 15, "15"), ("0.0002", 0.0002, "0.0002"),
    ("1e-5", "1e-5", "'1e-5'"),  # YAML 1.1 (PyYAML, as launch_ros) reads this as a string
    ("/tmp/run_1/bag", "/tmp/run_1/bag", "/tmp/run_1/bag"), ("/tmp/run 1", "/tmp/run 1", "'/tmp/run 1'"),
    ("'7'", "7", "'7'"), ("'*x'", "*x", "'*x'"), ("'yes'", "yes", "'yes'"), ("estimator", "estimator", "estimator"),
    ("'it''s: ok'", "it's: ok", "'it''s: ok'"),
])
def test_parameter_values_are_typed_as_launch_ros_does_and_quoted_for_rcl(tmp_path, text, typed, arg):
    body = f'<launch><node pkg="mems_ilc_ros" exec="stage_node"><param name="x" value="{text}"/></node></launch>'
    (p,) = processes(_write(tmp_path, body), {})
    assert p.params["x"] == typed and type(p.params["x"]) is type(typed)
    assert p.argv[-1] == f"x:={arg}"
    # rcl reads the -p value back as the same value and type
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    ctx = Context()
    rclpy.init(context=ctx, args=["--ros-args", "-p", p.argv[-1]], domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    try:
        node = Node("typing_probe", context=ctx, automatically_declare_parameters_from_overrides=True)
        value = node.get_parameter("x").value
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    assert value == typed and type(value) is type(typed)


def test_the_module_prints_the_command_lines():
    out = subprocess.run([os.path.join(os.path.dirname(os.sys.executable), "python"), "-m",
                          "mems_ilc_ros.launch_file", LAUNCH, "namespace:=lab1", "record:=false"],
                         capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=REPO), check=True).stdout
    lines = out.splitlines()
    assert len(lines) == 4 and all(line.endswith("-r __ns:=/lab1") for line in lines)
    bad = subprocess.run([os.path.join(os.path.dirname(os.sys.executable), "python"), "-m",
                          "mems_ilc_ros.launch_file", "start:=maybe"],
                         capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=REPO))
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and "start:='maybe'" in bad.stderr


# ---------------------------------------------------------------- the command lines run

def test_the_nodes_start_from_the_launch_command_lines_in_a_namespace(tmp_path):
    """Each executable accepts the command line the reader makes: node name, namespace, the
    experiment file and the -p overrides (use_sim_time read back over the parameter service).
    ilc_node is started by `mems-ilc --processes` from the same file once it declares autostart."""
    import rclpy
    from rcl_interfaces.srv import GetParameters
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    import yaml

    from mems_ilc_ros.core.auth import create_key_file
    doc = yaml.safe_load(open(os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")))
    doc["/**"]["ros__parameters"]["auth_key_file"] = create_key_file(str(tmp_path / "auth.key"))
    params_file = tmp_path / "with_key.yaml"
    params_file.write_text(yaml.safe_dump(doc))
    procs = processes(LAUNCH, {"namespace": "lab1", "params_file": str(params_file)})
    assert len(procs) == 5
    env = dict(os.environ)
    logs, running = {}, {}
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    try:
        for p in procs:
            logs[p.name] = open(tmp_path / f"{p.name}.log", "w")
            running[p.name] = subprocess.Popen(p.argv, env=env, cwd=tmp_path, stdout=logs[p.name],
                                               stderr=subprocess.STDOUT)
        probe = Node("launch_probe", context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(probe)
        want = {("/lab1", p.name) for p in procs}
        end = time.monotonic() + 40
        while time.monotonic() < end and not want <= set((ns, n) for n, ns in probe.get_node_names_and_namespaces()):
            for name, proc in running.items():
                assert proc.poll() is None, (tmp_path / f"{name}.log").read_text()
            time.sleep(0.1)
        seen = {(ns, n) for n, ns in probe.get_node_names_and_namespaces()}
        assert want <= seen, seen
        assert not any(ns == "/" and n in NODES for ns, n in seen)  # nothing outside the namespace
        for p in procs:
            cli = probe.create_client(GetParameters, f"{p.fqn}/get_parameters")
            assert cli.wait_for_service(timeout_sec=20), p.fqn
            fut = cli.call_async(GetParameters.Request(names=["use_sim_time", "experiment"]))
            executor.spin_until_future_complete(fut, timeout_sec=10)
            assert fut.done(), p.fqn
            values = fut.result().values
            assert values[0].bool_value is (p.name != "stage_node"), p.fqn
            assert values[1].string_value == "paper_d_sine4hz_kf_beta"  # the /** block of the file
        executor.shutdown()
        probe.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
        for proc in running.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        codes = {}
        for name, proc in running.items():
            try:
                codes[name] = proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                codes[name] = proc.wait()
            logs[name].close()
    for name, code in codes.items():
        assert code == 0, (tmp_path / f"{name}.log").read_text()
