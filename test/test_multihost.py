"""The graph over several test hosts (network namespaces): same figures as one process, and link faults."""
import pytest

from conftest import small_params
from test_graph import assert_same
from mems_ilc_ros import netns
from mems_ilc_ros.graph import GraphError, run_graph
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


def test_discovery_settings_of_a_run():
    from mems_ilc_ros.graph import DISCOVERY_ENV, PEERS_ENV, GraphRun
    p = small_params()
    env = {k: GraphRun(p, **kw)._discovery_env for k, kw in (
        ("local", {}), ("subnet", {"network": True}), ("list", {"network": True, "static_peers": ["10.0.0.1", "10.0.0.2"]}),
        ("text", {"static_peers": "10.0.0.1; 10.0.0.2;"}))}
    assert env["local"] == {DISCOVERY_ENV: "LOCALHOST", PEERS_ENV: ""}   # this machine only, whatever the shell says
    assert env["subnet"] == {DISCOVERY_ENV: "SUBNET"}                    # the shell's ROS_STATIC_PEERS, if any, stays
    assert env["list"] == env["text"] == {DISCOVERY_ENV: "LOCALHOST", PEERS_ENV: "10.0.0.1;10.0.0.2"}


@needs_netns
def test_experiment_d_over_three_hosts_equals_one_process(tmp_path):
    p = small_params(mode="estimator", trials=3, seed=4)
    # an in-process run first: the driver's own process, on host a, is unaffected by this one's DDS
    one = run_graph(p, run_dir=str(tmp_path / "one"))
    with netns.TestNet(tuple(THREE_HOSTS)) as net:
        spread = run_on_hosts(p, net, THREE_HOSTS, run_dir=str(tmp_path / "hosts"))
    assert net.exists() == []
    # each node ran where it was placed (its process found in that host's namespace); the driver is
    # the one on host a without a node name
    assert spread["placement"] == {"a": ["ilc_node", "stage_node"], "b": ["camera_node"],
                                   "c": ["estimator_node", "trial_recorder"]}
    assert spread["hosts"]["b"] == ["camera_node"]
    assert_same(one, spread, tol=1e-9)
    assert (tmp_path / "hosts" / "bag").is_dir()


@needs_netns
def test_static_peers_connect_three_hosts_without_multicast(tmp_path):
    """ROS_STATIC_PEERS (every host's address) with LOCALHOST discovery, on hosts that receive no multicast:
    multicast discovery finds nothing there, unicast discovery alone carries experiment D over three hosts,
    to the one-process figures."""
    p = small_params(mode="estimator", trials=2, seed=1)
    one = run_graph(p, run_dir=str(tmp_path / "one"))
    with netns.TestNet(tuple(THREE_HOSTS), multicast=False) as net:
        for host in net.hosts:  # no multicast route, and no group can be joined
            assert "224.0.0.0/4" not in netns.ip("-n", net.ns(host), "route", "show").stdout
            got = netns.ip("netns", "exec", net.ns(host), "sysctl", "-n", "net.ipv4.igmp_max_memberships").stdout
            assert got.strip() == "0"
        with pytest.raises(GraphError, match="graph not connected after 8 s"):
            run_on_hosts(p, net, THREE_HOSTS, run_dir=str(tmp_path / "multicast"), startup_timeout_s=8.0)
        spread = run_on_hosts(p, net, THREE_HOSTS, run_dir=str(tmp_path / "hosts"), discovery="static")
    assert net.exists() == []
    assert spread["placement"] == {"a": ["ilc_node", "stage_node"], "b": ["camera_node"],
                                   "c": ["estimator_node", "trial_recorder"]}
    assert_same(one, spread, tol=1e-9)
    with pytest.raises(ValueError, match="discovery 'dns': one of subnet, static"):
        run_on_hosts(p, net, THREE_HOSTS, run_dir=str(tmp_path / "x"), discovery="dns")


def test_a_repeat_names_the_node_whose_data_did_not_come():
    """What a cut link looks like to the ILC: the trial's frames (or its estimate) never come; the repeat's
    ilc/status carries the missing node as a value."""
    from test_trial_cycle import cycle, of, started
    from mems_ilc_ros.core import trial_cycle as tc
    import numpy as np

    for frames, node in ((0, "camera_node"), (2, "camera_node"), (None, "estimator_node")):
        c = cycle()
        s = started(c)
        lr = c.learner
        r = lr.reference
        c.handle(tc.StageStatus(1.0, "boot-1", "playing", s.key))
        c.handle(tc.Applied(1.0, s.key, 0, s.u))
        c.handle(tc.Truth(1.0, s.key, 0, r[:, lr.rates.truth_steps]))
        if frames != 0:  # none, the first two only (too few good ones), or all of them
            y = r[:, lr.rates.frame_steps]
            for f in range(y.shape[1] if frames is None else frames):
                c.handle(tc.Frame(1.0, s.key, f, y[:, f].copy(), np.ones(y.shape[0])))
        c.handle(tc.TrialDone(1.0, s.key, "boot-1"))
        out = c.handle(tc.Tick(1.0 + 2.1 * c.p["wait_timeout_s"], recorder_present=True))
        (status,) = [st for st in of(out, tc.Status) if st.values.get("missing")]
        assert status.values["missing"] == node and status.level == 1
        assert of(out, tc.Send)[0].key == tc.TrialId(s.key.run, 1, 2)


@needs_netns
def test_host_b_cut_for_5_s_mid_run_replays_the_trial_and_loses_none(tmp_path):
    from mems_ilc_ros.netfaults import once_in_bag, run_cut
    p = small_params(mode="estimator", trials=4, seed=4)
    r = run_cut(p, str(tmp_path / "cut"), "b", cut_s=5.0, after_trial=1)
    assert [e[0] for e in r["events"]] == ["cut", "restored"] and r["events"][0][2] == 2
    assert r["cut_s"] >= 5.0
    assert (2, "camera_node") in r["missing"]             # the ILC named what it missed, as a value
    trials = r["summary"]["trials"]
    assert [t["trial"] for t in trials] == [1, 2, 3, 4]   # no trial lost
    assert trials[1]["attempts"] >= 2                     # the cut trial was played again
    assert once_in_bag(r) and sorted(r["bag"]) == [1, 2, 3, 4]  # the bag holds each trial once


@needs_netns
def test_host_c_cut_for_5_s_as_a_trial_ends_replays_it_and_loses_none(tmp_path):
    """Host c (estimator and recorder) cut just before a trial ends: its estimate cannot come within the ILC's wait,
    the ILC names estimator_node, plays the trial again once the link is back, and the late data of
    the abandoned attempt change nothing."""
    from mems_ilc_ros.netfaults import once_in_bag, run_cut
    p = small_params(mode="estimator", trials=4, seed=4)
    r = run_cut(p, str(tmp_path / "cut"), "c", cut_s=5.0, after_trial=1, at="end")
    assert [e[0] for e in r["events"]] == ["cut", "restored"] and r["events"][0][2] == 2 and r["cut_s"] >= 5.0
    assert (2, "estimator_node") in r["missing"]
    trials = r["summary"]["trials"]
    assert [t["trial"] for t in trials] == [1, 2, 3, 4] and trials[1]["attempts"] >= 2
    assert once_in_bag(r) and sorted(r["bag"]) == [1, 2, 3, 4]
