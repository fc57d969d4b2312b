"""Test hosts as Linux network namespaces: several computers on one machine, for runs over a network.

    with TestNet(("a", "b", "c")) as net:          # root and `ip netns` needed (NetUnavailable otherwise)
        net.address("b")                            # '10.77.0.2'
        net.command("b", [exe, "--ros-args", ...])  # ['ip', 'netns', 'exec', NS_B, exe, ...]
        net.cut("b"); net.restore("b")              # host b's link down / up

The layout: a switch namespace holds a bridge; each host is a namespace of its own with one veth
pair, its end `eth0` (address 10.77.0.N/24, loopback up, a multicast route 224.0.0.0/4 for DDS
discovery; with multicast=False none, and no multicast group can be joined there), the other end on
the bridge. Every link is made inside the namespaces (`ip link add ...
netns`), so nothing is added to, or sent through, the machine's own interfaces; the subnet has no
route out. A host made `impaired` has its switch-side end off the bridge: a forwarder process
(forward() below, in the switch namespace) copies the frames between it and a second veth pair
into the bridge, dropping and delaying them.

Names are unique per run (mems-PID-N-...). Everything is removed on exit: the context manager, an
atexit hook and SIGTERM/SIGHUP handlers (installed while a net exists) delete the namespaces and
stop the forwarders; a net left behind by a process that was SIGKILLed is removed by the next
TestNet (its pid no longer runs). Every `ip` call is bounded in time (IP_TIMEOUT_S).
"""
from __future__ import annotations

import atexit
import contextlib
import itertools
import os
import re
import shutil
import signal
import subprocess
import sys
import threading

IP_TIMEOUT_S = 10.0
PREFIX = "mems"
SUBNET = "10.77.0"          # /24: hosts .1 .. .250, private, never routed anywhere
MULTICAST = "224.0.0.0/4"   # DDS discovery (SPDP) multicast
_counter = itertools.count(1)
_live: dict[str, "TestNet"] = {}
_handlers_installed = False


class NetUnavailable(RuntimeError):
    """Network namespaces cannot be made here; the message says why (tests skip with it)."""


class NetError(RuntimeError):
    """An `ip` command failed; the message holds the command and its one-line error."""


def unavailable_reason() -> str | None:
    """Why test hosts cannot be made on this machine, or None where they can."""
    if os.name != "posix" or not sys.platform.startswith("linux"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (run the tests as root, as CI does)"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    try:
        r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"`ip netns list` failed: {exc}"
    if r.returncode != 0:
        return f"`ip netns` does not work here: {r.stderr.strip().splitlines()[0] if r.stderr.strip() else r.returncode}"
    return None


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """One `ip` command, bounded by IP_TIMEOUT_S; NetError with its message where it fails."""
    cmd = ["ip", *args]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise NetError(f"{' '.join(cmd)}: no answer within {IP_TIMEOUT_S:.0f} s") from None
    if check and r.returncode != 0:
        raise NetError(f"{' '.join(cmd)}: {(r.stderr.strip() or 'exit ' + str(r.returncode)).splitlines()[0]}")
    return r


def _namespaces() -> list[str]:
    return [line.split()[0] for line in ip("netns", "list").stdout.splitlines() if line.strip()]


def remove_stale() -> list[str]:
    """Delete the namespaces of nets whose process no longer runs (one that was SIGKILLed)."""
    removed = []
    for ns in _namespaces():
        m = re.fullmatch(rf"{PREFIX}-(\d+)-\d+-\w+", ns)
        if not m or _pid_alive(int(m.group(1))):
            continue
        _kill_in(ns)
        ip("netns", "del", ns, check=False)
        removed.append(ns)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_in(ns: str):
    """SIGKILL whatever still runs in namespace ns (its nodes, a forwarder)."""
    r = ip("netns", "pids", ns, check=False)
    for pid in r.stdout.split():
        with contextlib.suppress(ProcessLookupError, ValueError):
            if int(pid) != os.getpid():
                os.kill(int(pid), signal.SIGKILL)


def _cleanup_all(*_args):
    for net in list(_live.values()):
        net.close()


def _on_signal(signum, _frame):
    _cleanup_all()
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def _install_handlers():
    global _handlers_installed
    if _handlers_installed:
        return
    _handlers_installed = True
    atexit.register(_cleanup_all)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            if signal.getsignal(sig) in (signal.SIG_DFL, None):
                signal.signal(sig, _on_signal)


class TestNet:
    """Hosts on one bridge, each a network namespace (see the module's text)."""

    __test__ = False  # not a pytest test class

    def __init__(self, hosts=("a", "b", "c"), impaired=(), loss=0.0, delay_s=0.0, jitter_s=0.0,
                 forward_limit_s: float = 600.0, seed: int = 0, multicast: bool = True):
        for h in hosts:
            if not re.fullmatch(r"[a-z][a-z0-9]{0,5}", h):
                raise ValueError(f"host name {h!r}: 1-6 lower-case letters or digits, a letter first")
        if len(set(hosts)) != len(hosts) or not 1 <= len(hosts) <= 250:
            raise ValueError(f"hosts {hosts!r}: 1 to 250 distinct names")
        unknown = set(impaired) - set(hosts)
        if unknown:
            raise ValueError(f"impaired host(s) {', '.join(sorted(unknown))} are not among {', '.join(hosts)}")
        self.hosts = tuple(hosts)
        self.multicast = bool(multicast)  # False: the hosts neither route nor receive multicast (static peers)
        self.impaired = tuple(impaired)
        self.impairment = {"loss": float(loss), "delay_s": float(delay_s), "jitter_s": float(jitter_s),
                           "limit_s": float(forward_limit_s), "seed": int(seed)}
        self.tag = f"{PREFIX}-{os.getpid()}-{next(_counter)}"
        self.switch = f"{self.tag}-sw"
        self.made: list[str] = []
        self.forwarders: dict[str, subprocess.Popen] = {}
        self.forwarder_logs: dict[str, str] = {}
        self._closed = False

    @classmethod
    def attached(cls, tag: str, hosts) -> "TestNet":
        """Another process's net (its tag and some of its hosts), to run things on: this object
        neither makes nor removes anything (close() does nothing)."""
        net = cls(tuple(hosts))
        net.tag, net.switch, net._closed = tag, f"{tag}-sw", True
        return net

    # ---- names
    def ns(self, host: str) -> str:
        if host not in self.hosts:
            raise KeyError(f"no host {host!r} (hosts: {', '.join(self.hosts)})")
        return f"{self.tag}-{host}"

    def address(self, host: str) -> str:
        return f"{SUBNET}.{self.hosts.index(host) + 1}"

    def command(self, host: str, argv: list[str]) -> list[str]:
        """argv run on host (inside its namespace)."""
        return ["ip", "netns", "exec", self.ns(host), *argv]

    # ---- making and removing
    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def open(self):
        why = unavailable_reason()
        if why:
            raise NetUnavailable(why)
        remove_stale()
        _install_handlers()
        _live[self.tag] = self
        try:
            self._make_switch()
            for host in self.hosts:
                self._make_host(host)
            for host in self.impaired:
                self._start_forwarder(host)
        except BaseException:
            self.close()
            raise
        return self

    def _add_ns(self, ns):
        ip("netns", "add", ns)
        self.made.append(ns)
        ip("-n", ns, "link", "set", "lo", "up")

    def _make_switch(self):
        self._add_ns(self.switch)
        ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        ip("-n", self.switch, "link", "set", "br0", "up")

    def _make_host(self, host):
        ns, port = self.ns(host), f"p-{host}"
        self._add_ns(ns)
        ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", port, "netns", self.switch)
        ip("-n", ns, "addr", "add", f"{self.address(host)}/24", "dev", "eth0")
        ip("-n", ns, "link", "set", "eth0", "up")
        if self.multicast:
            ip("-n", ns, "route", "add", MULTICAST, "dev", "eth0")
        else:  # no group can be joined, so no multicast is received (a socket may send it without a route)
            ip("netns", "exec", ns, "sysctl", "-q", "-w", "net.ipv4.igmp_max_memberships=0")
        if host in self.impaired:  # off the bridge: the forwarder joins it through f-HOST <-> g-HOST
            ip("link", "add", f"f-{host}", "netns", self.switch, "type", "veth", "peer", "name", f"g-{host}",
               "netns", self.switch)
            for dev in (f"f-{host}", f"g-{host}"):
                ip("-n", self.switch, "link", "set", dev, "up")
            ip("-n", self.switch, "link", "set", f"g-{host}", "master", "br0")
        else:
            ip("-n", self.switch, "link", "set", port, "master", "br0")
        ip("-n", self.switch, "link", "set", port, "up")

    def _start_forwarder(self, host):
        imp = self.impairment
        log = os.path.join("/tmp", f"{self.tag}-fwd-{host}.log")
        argv = [sys.executable, "-m", "mems_ilc_ros.netns", "forward", f"p-{host}", f"f-{host}",
                str(imp["loss"]), str(imp["delay_s"]), str(imp["jitter_s"]), str(imp["limit_s"]), str(imp["seed"])]
        with open(log, "w") as fh:
            self.forwarders[host] = subprocess.Popen(["ip", "netns", "exec", self.switch, *argv], stdout=fh,
                                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.forwarder_logs[host] = log

    def forwarder_counts(self, host) -> dict:
        """What host's forwarder did so far: {'frames': N, 'dropped': N} (its log's last line)."""
        with open(self.forwarder_logs[host]) as fh:
            lines = [ln for ln in fh.read().splitlines() if ln.startswith("frames ")]
        if not lines:
            return {"frames": 0, "dropped": 0}
        words = lines[-1].split()
        return {words[i]: int(words[i + 1]) for i in range(0, len(words) - 1, 2)}

    def close(self):
        """Stop the forwarders and whatever runs in the namespaces, delete them (safe to call twice)."""
        if self._closed:
            return
        self._closed = True
        for proc in self.forwarders.values():
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=3)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        for ns in reversed(self.made):
            _kill_in(ns)
            ip("netns", "del", ns, check=False)
        for log in self.forwarder_logs.values():
            with contextlib.suppress(OSError):
                os.remove(log)
        _live.pop(self.tag, None)

    def exists(self) -> list[str]:
        """The namespaces of this net that exist now (none after close())."""
        mine = set(self.made) | {self.switch} | {self.ns(h) for h in self.hosts}
        return sorted(mine & set(_namespaces()))

    # ---- faults
    def cut(self, host):
        """Host's link down (both ends): nothing crosses until restore(host)."""
        ip("-n", self.switch, "link", "set", f"p-{host}", "down")

    def restore(self, host):
        ip("-n", self.switch, "link", "set", f"p-{host}", "up")


def _no_udp_checksum(frame: bytes) -> bytes:
    """An IPv4 UDP frame with its UDP checksum set to 0 ("none", RFC 768). A veth leaves checksums to
    the receiver's offload (they are not filled in when captured), so a frame sent on as captured would
    be dropped by the receiving stack as corrupt; 0 makes it skip the check. Others pass unchanged."""
    if len(frame) < 42 or frame[12:14] != b"\x08\x00" or frame[23] != 17:
        return frame
    if int.from_bytes(frame[20:22], "big") & 0x1FFF:  # not the first fragment: no UDP header in it
        return frame
    at = 14 + (frame[14] & 0x0F) * 4 + 6
    return frame[:at] + b"\x00\x00" + frame[at + 2:]


def forward(a: str, b: str, loss: float, delay_s: float, jitter_s: float, limit_s: float, seed: int = 0) -> int:
    """Copy Ethernet frames between interfaces a and b (AF_PACKET raw sockets), each direction dropping
    a fraction `loss` and delaying the rest by delay_s +- jitter_s (uniform), for at most limit_s.
    Prints `frames N dropped N` now and then and at the end (TestNet.forwarder_counts reads it)."""
    import heapq
    import random
    import select
    import socket
    import time

    rng = random.Random(seed)
    socks = {}
    for name in (a, b):
        s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0003))  # ETH_P_ALL
        s.bind((name, 0))
        s.setblocking(False)
        socks[name] = s
    other = {socks[a]: socks[b], socks[b]: socks[a]}
    queue, seq, frames, dropped = [], 0, 0, 0
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    end = time.monotonic() + limit_s
    last_report = 0.0
    while not stop["now"] and time.monotonic() < end:
        now = time.monotonic()
        wait = min(0.05, max(0.0, queue[0][0] - now)) if queue else 0.05
        ready, _, _ = select.select(list(other), [], [], wait)
        for s in ready:
            for _ in range(64):
                try:
                    data, addr = s.recvfrom(65536)
                except BlockingIOError:
                    break
                except OSError:  # the link went down (a cut): nothing to read now
                    break
                if addr[2] == socket.PACKET_OUTGOING:  # what this socket itself sent
                    continue
                frames += 1
                if rng.random() < loss:
                    dropped += 1
                    continue
                due = time.monotonic() + delay_s + rng.uniform(-jitter_s, jitter_s)
                seq += 1
                heapq.heappush(queue, (due, seq, other[s], _no_udp_checksum(data)))
        now = time.monotonic()
        while queue and queue[0][0] <= now:
            _due, _seq, out, data = heapq.heappop(queue)
            with contextlib.suppress(OSError):
                out.send(data)
        if now - last_report > 1.0:
            last_report = now
            print(f"frames {frames} dropped {dropped}", flush=True)
    print(f"frames {frames} dropped {dropped}", flush=True)
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["forward"] and len(argv) in (7, 8):
        a, b = argv[1], argv[2]
        loss, delay, jitter, limit = (float(x) for x in argv[3:7])
        return forward(a, b, loss, delay, jitter, limit, int(argv[7]) if len(argv) == 8 else 0)
    print("usage: python -m mems_ilc_ros.netns forward IF_A IF_B LOSS DELAY_S JITTER_S LIMIT_S [SEED]",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
