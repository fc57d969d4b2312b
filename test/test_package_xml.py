"""package.xml declares a rosdep key for everything the code imports, and nothing else.

So `rosdep install --from-paths src` on a stock ROS 2 install leaves no node unable to import.
The Python keys are rosdistro's (rosdep/python.yaml): python3-rosbags-pip, python3-filterpy-pip,
python3-psutil, mcap-ros2-support (no key exists for the mcap reader alone; that pip package
requires it), python3-pytest, python3-pytest-xdist, python3-colcon-common-extensions,
python3-catkin-pkg.
"""
import ast
import os
import re
import sys

from catkin_pkg.package import parse_package

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# top-level import -> rosdep key
KEYS = {
    "rclpy": "rclpy", "std_msgs": "std_msgs", "sensor_msgs": "sensor_msgs", "diagnostic_msgs": "diagnostic_msgs",
    "std_srvs": "std_srvs", "rcl_interfaces": "rcl_interfaces", "rosgraph_msgs": "rosgraph_msgs",
    "ament_index_python": "ament_index_python", "lifecycle_msgs": "lifecycle_msgs",
    "numpy": "python3-numpy", "scipy": "python3-scipy", "cv2": "python3-opencv", "yaml": "python3-yaml",
    "matplotlib": "python3-matplotlib", "psutil": "python3-psutil", "rosbags": "python3-rosbags-pip",
    "ruamel": "python3-ruamel.yaml",
    "filterpy": "python3-filterpy-pip", "mcap": "mcap-ros2-support", "mcap_ros2": "mcap-ros2-support",
    "pytest": "python3-pytest", "catkin_pkg": "python3-catkin-pkg", "websockets": "python3-websockets",
}
# imports rosdistro has no key for (package.xml says so in a comment; requirements.txt pins them)
NO_KEY = {"foxglove": "foxglove-sdk"}  # live.py only: `mems-ilc run --live`
# used other than by import: what for, checked below
LAUNCH_KEYS = {"ros2launch", "launch_xml", "launch_ros"}  # launch/*.launch.xml
TOOL_KEYS = {"python3-pytest-xdist", "python3-colcon-common-extensions"}  # pytest -n; colcon in tests


def _imports(folder):
    found = {}
    for dirpath, _dirs, files in os.walk(os.path.join(REPO, folder)):
        for f in files:
            if not f.endswith(".py"):
                continue
            path = os.path.join(dirpath, f)
            tree = ast.parse(open(path).read(), path)
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                for n in names:
                    found.setdefault(n.split(".")[0], set()).add(os.path.relpath(path, REPO))
    local = {"mems_ilc_ros", "conftest"} | {f[:-3] for f in os.listdir(os.path.join(REPO, "test")) if f.endswith(".py")}
    return {m: where for m, where in found.items() if m not in sys.stdlib_module_names and m not in local}


def _declared():
    pkg = parse_package(os.path.join(REPO, "package.xml"))
    pkg.validate()  # format 3 rules (catkin_pkg, what bloom and rosdep read)
    return pkg, {d.name for d in pkg.exec_depends}, {d.name for d in pkg.test_depends}


def test_every_import_has_a_declared_rosdep_key():
    _pkg, run, test = _declared()
    runtime, tests = _imports("mems_ilc_ros"), _imports("test")
    assert all(pip in open(os.path.join(REPO, "package.xml")).read() for pip in NO_KEY.values())
    runtime = {m: w for m, w in runtime.items() if m not in NO_KEY}
    tests = {m: w for m, w in tests.items() if m not in NO_KEY}
    unknown = sorted((set(runtime) | set(tests)) - set(KEYS))
    assert not unknown, f"no rosdep key known for {unknown}: add it to package.xml and KEYS"
    missing_run = {KEYS[m]: sorted(w) for m, w in runtime.items() if KEYS[m] not in run}
    assert not missing_run, f"exec_depend missing for {missing_run}"
    missing_test = {KEYS[m]: sorted(w) for m, w in tests.items() if KEYS[m] not in run | test}
    assert not missing_test, f"test_depend missing for {missing_test}"


def test_nothing_is_declared_that_nothing_uses():
    _pkg, run, test = _declared()
    runtime_keys = {KEYS[m] for m in _imports("mems_ilc_ros") if m not in NO_KEY}
    test_keys = {KEYS[m] for m in _imports("test") if m not in NO_KEY}
    assert run - runtime_keys == LAUNCH_KEYS, f"exec_depend without a use: {sorted(run - runtime_keys - LAUNCH_KEYS)}"
    assert test - test_keys - runtime_keys == TOOL_KEYS
    assert "geometry_msgs" not in run | test
    # the uses claimed for the keys that are not imports
    assert [f for f in os.listdir(os.path.join(REPO, "launch")) if f.endswith(".launch.xml")]
    assert re.search(r"pytest\b.* -n ", open(os.path.join(REPO, "Makefile")).read())
    assert "colcon" in open(os.path.join(REPO, "test", "test_colcon_layout.py")).read()


def test_license_file_sits_beside_the_licence_tag_and_setup_py_says_the_same():
    pkg, _run, _test = _declared()
    assert [(lic, lic.file) for lic in pkg.licenses] == [("Apache-2.0", "LICENSE")]
    text = open(os.path.join(REPO, "LICENSE")).read()
    assert text.lstrip().startswith("Apache License") and "Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text  # the whole text, not a pointer to it
    setup_py = open(os.path.join(REPO, "setup.py")).read()
    assert 'license="Apache-2.0"' in setup_py and '"LICENSE"' in setup_py
