"""The node graph spread over several hosts: each node's process, and the driver, on the host a layout gives.

    layout = {"a": ("driver", "stage_node", "ilc_node"), "b": ("camera_node",),
              "c": ("estimator_node", "trial_recorder")}          # THREE_HOSTS
    with netns.TestNet(tuple(layout)) as net:
        summary = run_on_hosts(params, net, layout, run_dir="runs/d3")

The nodes are started from the package's launch file as in `--processes` runs (graph.py, launch_file.
graph_processes), each inside its host's network namespace; the driver (mems-ilc's own node) runs in
a process of its own started on its host, which starts the nodes. Every process gets the
run's ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET (discovery by multicast on the hosts'
subnet: no peer list to keep; or, with discovery="static", LOCALHOST and ROS_STATIC_PEERS naming every
host: unicast discovery where the network carries no multicast) and FASTDDS_BUILTIN_TRANSPORTS=UDPv4, so that all data cross the links
(no shared memory between processes on one machine), and FASTRTPS_DEFAULT_PROFILES_FILE names
RUN_DIR/fastdds_profiles.xml: reliable writers' heartbeats every 0.1 s instead of 3 s, so that a
message lost on the network is sent again within a fraction of a second. stage_node's /clock gives
every host the same sim time.
"""
from __future__ import annotations

import os

from .core.params import GRAPH_NODES

DRIVER = "driver"
TRANSPORT_ENV = "FASTDDS_BUILTIN_TRANSPORTS"
PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"  # Fast DDS 2.x (the Jazzy wheels' 2.14)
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
DISCOVERY = ("subnet", "static")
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


def network_env(profiles_file: str) -> dict:
    """The environment of every process of a run over hosts: UDPv4 only and the network profile."""
    return dict(os.environ, **{TRANSPORT_ENV: "UDPv4", PROFILES_ENV: os.path.abspath(profiles_file)})


def run_on_hosts(params: dict, net, layout: dict, run_dir: str, record: bool | None = None, hook=None,
                 domain_id=None, startup_timeout_s: float = 60.0, timeout_s: float = 3600.0,
                 discovery: str = "subnet") -> dict:
    """Every trial through the graph with the nodes on layout's hosts of net (a netns.TestNet).

    The driver runs in a process of its own started on its host (a process whose DDS first ran on
    another host does not reach the hosts: Fast DDS keeps what it found at its first use), so an
    on_spin hook is named, not passed: hook = {"kind": "cut", ...} (HOOKS). Returns the summary as
    run_graph's, with 'hosts' (the layout), 'placement' (the nodes found running in each host's
    namespace after the first trial) and 'hook' (what the hook reported). GraphError if it failed.

    discovery: "subnet" (multicast on the hosts' subnet) or "static" (ROS_STATIC_PEERS: every host's
    address, with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST: unicast only, for networks without multicast)."""
    import json
    import subprocess
    import sys

    from .graph import GraphError

    if discovery not in DISCOVERY:
        raise ValueError(f"discovery {discovery!r}: one of {', '.join(DISCOVERY)}")
    rec = bool(params["trial_recorder"]["record"] if record is None else record)
    where = host_of(layout, rec)
    os.makedirs(run_dir, exist_ok=True)
    spec = {"params": params, "layout": {h: list(n) for h, n in layout.items()}, "tag": net.tag,
            "hosts": list(net.hosts), "run_dir": os.path.abspath(run_dir), "record": rec, "hook": hook,
            "domain_id": int(os.environ.get("ROS_DOMAIN_ID", "0")) if domain_id is None else int(domain_id),
            "startup_timeout_s": startup_timeout_s,
            "static_peers": [net.address(h) for h in net.hosts] if discovery == "static" else []}
    spec_path = os.path.join(run_dir, "hosts_run.json")
    with open(spec_path, "w") as fh:
        json.dump(spec, fh)
    env = network_env(write_profiles(os.path.join(run_dir, "fastdds_profiles.xml")))
    result_path = os.path.join(run_dir, "hosts_result.json")
    with open(os.path.join(run_dir, "driver.log"), "w") as log:
        proc = subprocess.Popen(net.command(where[DRIVER], [sys.executable, "-m", "mems_ilc_ros.multihost",
                                                            spec_path, result_path]),
                                env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        try:
            proc.wait(timeout=timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if not os.path.exists(result_path):
        raise GraphError(f"the driver on host {where[DRIVER]} exited with code {proc.returncode} and no result "
                         f"(log: {os.path.join(run_dir, 'driver.log')})")
    with open(result_path) as fh:
        result = json.load(fh)
    if result.get("error"):
        raise GraphError(result["error"])
    return result["summary"]


# ---- the driver's process, on its host

def _placement(net, layout) -> dict:
    """{host: node names (`__node:=NAME`) of the processes running in its namespace}."""
    from . import netns
    out = {}
    for h in layout:
        names = set()
        for pid in netns.ip("netns", "pids", net.ns(h)).stdout.split():
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as fh:
                    args = fh.read().split(b"\0")
            except OSError:
                continue
            names |= {a.decode()[8:] for a in args if a.startswith(b"__node:=")}
        out[h] = sorted(names)
    return out


def _hook(spec, net, report: dict):
    """The run's on_spin hook: the placement seen after the first trial, and spec's named hook (HOOKS)."""
    extra = None
    if spec["hook"]:
        from .netfaults import HOOKS
        kind = spec["hook"]["kind"]
        extra = HOOKS[kind](net, report, **{k: v for k, v in spec["hook"].items() if k != "kind"})

    def hook(handle):
        if "placement" not in report and handle.driver.records:
            report["placement"] = _placement(net, spec["layout"])
        if extra:
            extra(handle)
    return hook


def _driver_main(spec_path: str, result_path: str) -> int:
    import json

    from . import netns
    from .graph import GraphRun, one_line

    with open(spec_path) as fh:
        spec = json.load(fh)
    net = netns.TestNet.attached(spec["tag"], spec["hosts"])
    where = host_of(spec["layout"], spec["record"])
    report, result = {}, {}
    run = GraphRun(spec["params"], processes=True, domain_id=spec["domain_id"], run_dir=spec["run_dir"],
                   startup_timeout_s=spec["startup_timeout_s"], record=spec["record"],
                   on_spin=_hook(spec, net, report), network=True,
                   wrap=lambda name, argv: net.command(where[name], argv), static_peers=spec.get("static_peers"))
    try:
        result["summary"] = run.run()
    except BaseException as exc:  # noqa: BLE001 - reported to the caller in one line
        result["error"] = one_line(exc)
        result["summary"] = run.summary()
    result["summary"].update(hosts=spec["layout"], placement=report.pop("placement", None), hook=report)
    with open(result_path + ".part", "w") as fh:
        json.dump(result, fh)
    os.replace(result_path + ".part", result_path)
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(_driver_main(sys.argv[1], sys.argv[2]))
