"""Shared fixtures. Each pytest-xdist worker gets its own ROS_DOMAIN_ID so parallel graph tests
do not cross-talk (equal topic names in one domain would); set before rclpy is imported.
MEMS_ILC_TEST_DOMAIN_BASE (default 40) moves the whole range, for two suites run side by side."""
import os

_worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
_index = int("".join(ch for ch in _worker if ch.isdigit()) or 0)
os.environ["ROS_DOMAIN_ID"] = str(int(os.environ.get("MEMS_ILC_TEST_DOMAIN_BASE", "40")) + _index)

import pytest  # noqa: E402

from mems_ilc_ros.paper import config_dir  # noqa: E402


@pytest.fixture
def experiments_dir():
    return config_dir()


def small_params(mode="estimator", trials=3, beta=True, duration_s=0.5, seed=0, **extra):
    """A short, small-frame experiment for fast tests (same code paths as the paper's)."""
    from mems_ilc_ros.core.params import load_experiment

    name = "paper_d_sine4hz_kf_beta.yaml" if mode == "estimator" else "paper_b_sine4hz_10hz.yaml"
    p = load_experiment(os.path.join(config_dir(), name), {"seed": seed, "duration_s": duration_s})
    p["ilc_node"]["trials"] = trials
    p["estimator_node"]["beta_correction"] = beta
    for node in ("camera_node",):
        p[node]["width_px"] = 400
        p[node]["height_px"] = 160
    for key, value in extra.items():
        node, name = key.split("__")
        p[node][name] = value
    return p


class RosHarness:
    """A fresh rclpy Context per test (the rclpy/test pattern), nodes on one executor, and the run's
    key, which the tests' own messages carry (tagged() below) like a node of the run."""

    current_key = None

    def __init__(self, tmp_path, params=None):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        from mems_ilc_ros.graph import write_param_file

        from mems_ilc_ros.core.auth import create_key_file

        self.params = params if params is not None else small_params()
        from mems_ilc_ros.core.auth import load_key

        self.key_file = create_key_file(str(tmp_path / "auth.key"))
        self.key = RosHarness.current_key = load_key(self.key_file)
        for values in self.params.values():
            values.setdefault("auth_key_file", self.key_file)
            if not values["auth_key_file"]:
                values["auth_key_file"] = self.key_file
        self.param_file = write_param_file(self.params, str(tmp_path / "params.yaml"))
        self.context = Context()
        rclpy.init(context=self.context, args=["--ros-args", "--params-file", self.param_file],
                   domain_id=int(os.environ["ROS_DOMAIN_ID"]))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, name):
        from rclpy.node import Node
        return self.add(Node(name, context=self.context))

    def spin_until(self, cond, timeout=10.0):
        import time
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return cond()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self):
        import rclpy
        self.executor.shutdown()
        for n in self.nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def ros(tmp_path):
    h = RosHarness(tmp_path)
    yield h
    h.close()


def tagged(codec, *args, **kwargs):
    """A message made by a wire codec with the current harness's key: as a node of the run makes it."""
    return codec(*args, key=RosHarness.current_key, **kwargs)
