"""The node graph spread over several hosts: each node's process, and the driver, on the host a layout gives.

    layout = {"a": ("driver", "stage_node", "ilc_node"), "b": ("camera_node",),
              "c": ("estimator_node", "trial_recorder")}          # THREE_HOSTS
    with netns.TestNet(tuple(layout)) as net:
        summary = run_on_hosts(params, net, layout, run_dir="runs/d3")

The nodes are started from the package's launch file as in `--processes` runs (graph.py, launch_file.
graph_processes), each inside its host's network namespace; the driver (mems-ilc's own node) runs in
this process with its thread moved into its host's namespace for the run. Every process gets the
run's ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET (discovery by multicast on the hosts'
subnet: no peer list to keep) and FASTDDS_BUILTIN_TRANSPORTS=UDPv4, so that all data cross the links
(no shared memory between processes on one machine), and FASTRTPS_DEFAULT_PROFILES_FILE names
RUN_DIR/fastdds_profiles.xml: reliable writers' heartbeats every 0.1 s instead of 3 s, so that a
message lost on the network is sent again within a fraction of a second. stage_node's /clock gives every host the same
sim time.
"""
from __future__ import annotations

import contextlib
import os

from .core.params import GRAPH_NODES

DRIVER = "driver"
TRANSPORT_ENV = "FASTDDS_BUILTIN_TRANSPORTS"
PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"  # Fast DDS 2.x (the Jazzy wheels' 2.14)
NETWORK_SETTLE_S = 1.5   # the wait after the driver sees a connected graph, before ilc/start
HEARTBEAT_PERIOD_S = 0.1  # Fast DDS's default is 3 s: a reliable message lost last in a burst waits that long
PROFILES_XML = """<?xml version="1.0" encoding="UTF-8"?>
<!-- Reliable writers announce what they sent every {ns} ns (Fast DDS's default: 3 s), so that a
     message lost on the network is asked for again within about that long. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="mems_ilc_network_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>{ns}</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""
THREE_HOSTS = {"a": (DRIVER, "stage_node", "ilc_node"), "b": ("camera_node",),
               "c": ("estimator_node", "trial_recorder")}


class LayoutError(ValueError):
    """A layout that does not place every node of the run exactly once; the message says which."""


def host_of(layout: dict, record: bool) -> dict:
    """{node or 'driver': host} of layout, checked: every node of the run on exactly one host."""
    where = {}
    for host, nodes in layout.items():
        for n in nodes:
            if n in where:
                raise LayoutError(f"{n} is placed on both {where[n]} and {host}")
            where[n] = host
    need = set(GRAPH_NODES) | {DRIVER} | ({"trial_recorder"} if record else set())
    missing, extra = sorted(need - set(where)), sorted(set(where) - need)
    if missing:
        raise LayoutError(f"no host for {', '.join(missing)}")
    if extra:
        raise LayoutError(f"{', '.join(extra)} is not a node of this run (nodes: {', '.join(sorted(need))})")
    return where


def write_profiles(path: str, heartbeat_period_s: float = HEARTBEAT_PERIOD_S) -> str:
    """The Fast DDS profile file of a run over a network (PROFILES_XML) at path."""
    with open(path, "w") as fh:
        fh.write(PROFILES_XML.format(ns=int(round(heartbeat_period_s * 1e9))))
    return path


def _run(run) -> dict:
    """GraphRun.run() with a longer settle between a connected graph and the first trial: the driver
    sees every reader, but each writer on another host matches them on its own, a moment later."""
    import time
    try:
        run.start()
        end = time.monotonic() + NETWORK_SETTLE_S
        while time.monotonic() < end:
            run.executor.spin_once(timeout_sec=0.02)
        summary = run.play()
    except BaseException:
        run.close()
        raise
    problems = run.close()
    if problems:
        from .graph import GraphError
        raise GraphError("; ".join(problems))
    return summary


@contextlib.contextmanager
def network_env(profiles_file: str):
    """UDPv4 only and the network profile, for this process and the nodes it starts (they inherit
    os.environ); the values before are put back after."""
    set_to = {TRANSPORT_ENV: "UDPv4", PROFILES_ENV: os.path.abspath(profiles_file)}
    before = {k: os.environ.get(k) for k in set_to}
    os.environ.update(set_to)
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_on_hosts(params: dict, net, layout: dict, run_dir: str, record: bool | None = None, on_spin=None,
                 progress=None, domain_id=None, startup_timeout_s: float = 60.0) -> dict:
    """Every trial through the graph with the nodes on layout's hosts of net (a netns.TestNet); the
    summary as run_graph's, with 'hosts' (the layout) added."""
    from .graph import GraphRun

    rec = bool(params["trial_recorder"]["record"] if record is None else record)
    where = host_of(layout, rec)

    def wrap(name, argv):
        return net.command(where[name], argv)

    os.makedirs(run_dir, exist_ok=True)
    profiles = write_profiles(os.path.join(run_dir, "fastdds_profiles.xml"))
    with network_env(profiles), net.entered(where[DRIVER]):
        run = GraphRun(params, processes=True, progress=progress, domain_id=domain_id, run_dir=run_dir,
                       startup_timeout_s=startup_timeout_s, record=rec, on_spin=on_spin, network=True, wrap=wrap)
        summary = _run(run)
    summary["hosts"] = {h: list(nodes) for h, nodes in layout.items()}
    return summary
