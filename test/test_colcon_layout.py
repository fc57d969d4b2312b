"""The package builds with colcon into the layout `ros2 run` resolves, and each executable runs from it.

`ros2 run mems_ilc_ros stage_node` looks the package up in the ament index (AMENT_PREFIX_PATH)
and starts <prefix>/lib/mems_ilc_ros/stage_node. This test does the same with
ament_index_python, without a home-made `ros2`.
"""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NODES = ("stage_node", "camera_node", "estimator_node", "ilc_node", "trial_recorder")


def _colcon():
    exe = os.path.join(os.path.dirname(sys.executable), "colcon")
    if not os.access(exe, os.X_OK):
        exe = shutil.which("colcon")
    if not exe:
        pytest.skip("colcon (pip colcon-common-extensions) is not installed")
    return exe


@pytest.fixture(scope="module")
def install(tmp_path_factory):
    colcon = _colcon()
    root = tmp_path_factory.mktemp("colcon")
    src = root / "src" / "mems_ilc_ros"
    # what a user copies into src/: the tracked files and new ones not yet committed (not the ignored)
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split()
    for f in files:
        if not os.path.isfile(os.path.join(REPO, f)):  # deleted in the work tree
            continue
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(os.path.join(REPO, f), src / f)
    listed = subprocess.run([colcon, "list", "--base-paths", str(root / "src")], capture_output=True, text=True,
                            check=True).stdout
    assert "(ros.ament_python)" in listed, listed
    subprocess.run([colcon, "--log-base", str(root / "log"), "build", "--base-paths", str(root / "src"),
                    "--build-base", str(root / "build"), "--install-base", str(root / "install")],
                   cwd=root, check=True, capture_output=True, text=True)
    return root / "install"


def _env(install):
    prefix = install / "mems_ilc_ros"
    site = next((prefix / "lib").glob("python3*/site-packages"))
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = str(prefix)
    env["PYTHONPATH"] = str(site) + os.pathsep + env.get("PYTHONPATH", "")
    return env, site


def test_layout_and_ament_index(install):
    env, _site = _env(install)
    code = ("from ament_index_python.packages import get_package_prefix, get_package_share_directory;"
            "import os;p=get_package_prefix('mems_ilc_ros');print(p);"
            "print(os.listdir(os.path.join(p,'lib','mems_ilc_ros')));"
            "print(os.listdir(os.path.join(get_package_share_directory('mems_ilc_ros'),'config','experiments')))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert str(install / "mems_ilc_ros") in out
    for n in NODES:
        assert n in out
        assert os.access(install / "mems_ilc_ros" / "lib" / "mems_ilc_ros" / n, os.X_OK)
    assert "paper_d_sine4hz_kf_beta.yaml" in out
    assert (install / "mems_ilc_ros" / "share" / "ament_index" / "resource_index" / "packages" / "mems_ilc_ros").exists()
    share = install / "mems_ilc_ros" / "share" / "mems_ilc_ros"
    assert (share / "LICENSE").read_text() == open(os.path.join(REPO, "LICENSE")).read()
    assert "Apache License" in (share / "LICENSE").read_text()
    assert (share / "launch" / "experiment.launch.xml").read_text() == open(
        os.path.join(REPO, "launch", "experiment.launch.xml")).read()
    # the installed metadata carries the stage drivers' entry points (stage_driver.py reads them)
    code = ("import json;from importlib.metadata import distribution;d=distribution('mems_ilc_ros');"
            "print(json.dumps([str(d.locate_file('')),[[e.name,e.value] for e in d.entry_points "
            "if e.group=='mems_ilc_ros.stage_drivers']]))")
    where, drivers = json.loads(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                               text=True, check=True, cwd=install).stdout)
    assert where.startswith(str(_site)) and drivers == [["sim", "mems_ilc_ros.sim_driver:SimDriver"]]


def test_the_installed_launch_file_names_the_installed_executables_and_experiments(install, tmp_path):
    """What `ros2 launch mems_ilc_ros experiment.launch.xml` resolves in the install space, read by
    the package's own reader from the installed copy (the one ros2 launch would find)."""
    env, site = _env(install)
    code = ("import json;from mems_ilc_ros import launch_file as L;f=L.default_launch_file();"
            "print(json.dumps([L.__file__,f,[[p.name,p.namespace,p.path,p.params_files,p.params]"
            " for p in L.processes(f,{'experiment':'paper_b_sine4hz_10hz','namespace':'lab1'})]]))")
    mod, path, procs = json.loads(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                                 text=True, check=True, cwd=tmp_path).stdout)
    prefix = install / "mems_ilc_ros"
    assert mod.startswith(str(site))
    assert path == str(prefix / "share" / "mems_ilc_ros" / "launch" / "experiment.launch.xml")
    assert [p[0] for p in procs] == list(NODES)
    exp = str(prefix / "share" / "mems_ilc_ros" / "config" / "experiments" / "paper_b_sine4hz_10hz.yaml")
    for name, ns, exe, files, params in procs:
        assert ns == "/lab1"
        assert exe == str(prefix / "lib" / "mems_ilc_ros" / name)
        assert files == [exp]
        assert params["use_sim_time"] is (name != "stage_node")


def _count(text, where):
    m = re.search(r"(\d+) tests?, (\d+) errors?, (\d+) failures?, (\d+) skipped", text)
    assert m, f"no test count in {where}: {text}"
    return tuple(int(x) for x in m.groups())


def test_colcon_test_runs_the_pytest_suite_and_reports_its_count(install):
    """`colcon test` runs pytest (setup.py's tests_require names it) on a fast subset of the suite,
    and `colcon test-result` reports as many tests as pytest collects for that subset, all passed."""
    colcon = _colcon()
    root = install.parent
    subset = ["test/test_progress.py", "test/test_references.py"]
    collected = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
                                *subset], cwd=root / "src" / "mems_ilc_ros", capture_output=True, text=True)
    n = int(re.search(r"(\d+) tests? collected", collected.stdout).group(1))
    assert n > 0
    run = subprocess.run([colcon, "--log-base", str(root / "log"), "test", "--base-paths", str(root / "src"),
                          "--build-base", str(root / "build"), "--install-base", str(root / "install"),
                          "--packages-select", "mems_ilc_ros", "--event-handlers", "console_direct+",
                          "--pytest-args", *subset], cwd=root, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert f"{n} passed" in run.stdout, run.stdout[-3000:]  # pytest's own line, through colcon
    junit = root / "build" / "mems_ilc_ros" / "pytest.xml"
    assert junit.exists()
    result = subprocess.run([colcon, "test-result", "--test-result-base", str(root / "build"), "--all"],
                            cwd=root, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert _count(result.stdout, "colcon test-result") == (n, 0, 0, 0)
    summary = [line for line in result.stdout.splitlines() if line.startswith("Summary:")]
    assert summary and _count(summary[0], "the summary") == (n, 0, 0, 0)


@pytest.mark.parametrize("name", NODES)
def test_each_executable_starts_from_the_index_and_stops_on_sigint(install, name, tmp_path):
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    env, site = _env(install)
    resolve = ("from ament_index_python.packages import get_package_prefix;import os;"
               f"print(os.path.join(get_package_prefix('mems_ilc_ros'),'lib','mems_ilc_ros','{name}'))")
    exe = subprocess.run([sys.executable, "-c", resolve], env=env, capture_output=True, text=True,
                         check=True).stdout.strip()
    params = install / "mems_ilc_ros" / "share" / "mems_ilc_ros" / "config" / "experiments" / "paper_d_sine4hz_kf_beta.yaml"
    log = open(tmp_path / "node.log", "w")
    from mems_ilc_ros.core.auth import create_key_file
    key_file = create_key_file(str(tmp_path / "auth.key"))  # the run's key: stage_node refuses to start without
    args = [exe, "--ros-args", "--params-file", str(params), "-p", f"auth_key_file:={key_file}"]
    if name == "trial_recorder":
        args += ["-p", f"bag_path:={tmp_path / 'bag'}"]
    proc = subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    try:
        probe = Node("layout_probe", context=ctx)
        end = time.monotonic() + 30
        while time.monotonic() < end and name not in probe.get_node_names():
            assert proc.poll() is None, (tmp_path / "node.log").read_text()
            time.sleep(0.1)
        assert name in probe.get_node_names(), (tmp_path / "node.log").read_text()
        # the name shows as soon as the node exists; wait for the end of its start-up (its last publisher)
        last_pub = {"stage_node": "stage/status", "camera_node": "camera/image_raw",
                    "estimator_node": "estimator/status", "ilc_node": "ilc/reference",
                    "trial_recorder": "trial_recorder/status"}[name]
        while time.monotonic() < end and probe.count_publishers(last_pub) < 1:
            time.sleep(0.05)
        assert probe.count_publishers(last_pub) >= 1, (tmp_path / "node.log").read_text()
        time.sleep(0.3)
        probe.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        log.close()
    text = (tmp_path / "node.log").read_text()
    assert code == 0, text
    if name == "trial_recorder":
        assert (tmp_path / "bag" / "metadata.yaml").exists()  # closed cleanly on SIGINT
    assert "Traceback" not in text, text
    # it ran the installed copy, not the source tree
    assert str(site) in subprocess.run([sys.executable, "-c", "import mems_ilc_ros;print(mems_ilc_ros.__file__)"],
                                       env=env, capture_output=True, text=True, cwd=tmp_path).stdout


def test_unknown_parameter_makes_the_executable_fail_naming_it(install, tmp_path):
    env, _ = _env(install)
    exe = install / "mems_ilc_ros" / "lib" / "mems_ilc_ros" / "ilc_node"
    bad = tmp_path / "bad.yaml"
    bad.write_text("ilc_node:\n  ros__parameters:\n    gama: 0.07\n")
    r = subprocess.run([str(exe), "--ros-args", "--params-file", str(bad)], env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "'gama'" in r.stderr
