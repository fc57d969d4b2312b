"""The graph over several test hosts (network namespaces): same figures as one process, and link faults."""
import os
import subprocess

import pytest

from conftest import small_params
from test_graph import assert_same
from mems_ilc_ros import netns
from mems_ilc_ros.graph import run_graph
from mems_ilc_ros.multihost import THREE_HOSTS, LayoutError, host_of, run_on_hosts

WHY = netns.unavailable_reason()
needs_netns = pytest.mark.skipif(WHY is not None, reason=f"test hosts cannot be made: {WHY}")


def test_a_layout_places_every_node_once():
    assert host_of(THREE_HOSTS, record=True)["camera_node"] == "b"
    with pytest.raises(LayoutError, match="no host for trial_recorder"):
        host_of({"a": ("driver", "stage_node", "ilc_node", "camera_node", "estimator_node")}, record=True)
    with pytest.raises(LayoutError, match="both a and b"):
        host_of(dict(THREE_HOSTS, b=("camera_node", "ilc_node")), record=True)
    with pytest.raises(LayoutError, match="trial_recorder is not a node of this run"):
        host_of(THREE_HOSTS, record=False)


def _nodes_in(ns):
    """The node names (`__node:=NAME`) of the processes running in namespace ns."""
    names = set()
    for pid in netns.ip("netns", "pids", ns).stdout.split():
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                args = fh.read().split(b"\0")
        except OSError:
            continue
        names |= {a.decode()[8:] for a in args if a.startswith(b"__node:=")}
    return names


def _inode(path):
    return os.stat(path).st_ino


@needs_netns
def test_experiment_d_over_three_hosts_equals_one_process(tmp_path):
    p = small_params(mode="estimator", trials=3, seed=4)
    seen = {}

    def where(handle):
        if not seen and handle.driver.records:
            seen.update({h: _nodes_in(net.ns(h)) for h in net.hosts})
            seen["driver"] = _inode("/proc/thread-self/ns/net") == _inode(f"/run/netns/{net.ns('a')}")

    with netns.TestNet(tuple(THREE_HOSTS)) as net:
        spread = run_on_hosts(p, net, THREE_HOSTS, run_dir=str(tmp_path / "hosts"), on_spin=where)
    assert net.exists() == []
    assert seen == {"a": {"stage_node", "ilc_node"}, "b": {"camera_node"},
                    "c": {"estimator_node", "trial_recorder"}, "driver": True}
    assert spread["hosts"]["b"] == ["camera_node"]
    assert_same(run_graph(p, run_dir=str(tmp_path / "one")), spread, tol=1e-9)
    assert (tmp_path / "hosts" / "bag").is_dir()
