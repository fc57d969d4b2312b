"""The test-host harness (mems_ilc_ros/netns.py): namespaces, their links, their removal, the forwarder."""
import subprocess
import sys
import textwrap

import pytest

from mems_ilc_ros import netns

WHY = netns.unavailable_reason()
needs_netns = pytest.mark.skipif(WHY is not None, reason=f"test hosts cannot be made: {WHY}")

ECHO = textwrap.dedent("""
    import socket, sys, time
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if sys.argv[1] == "serve":
        s.bind(("0.0.0.0", 9999)); s.settimeout(10)
        while True:
            d, a = s.recvfrom(2000); s.sendto(d, a)
    def ask(i, timeout):
        s.settimeout(timeout); t = time.monotonic(); s.sendto(str(i).encode(), (sys.argv[2], 9999))
        while time.monotonic() - t < timeout:
            try:
                if s.recvfrom(2000)[0] == str(i).encode():
                    return time.monotonic() - t
            except socket.timeout:
                break
        return None
    if sys.argv[4] == "wait":  # until the server answers (it may not be bound yet)
        end = time.monotonic() + 10
        while ask(-1, 0.5) is None and time.monotonic() < end:
            pass
    rtt = [r for r in (ask(i, 0.25) for i in range(int(sys.argv[3]))) if r is not None]
    print(len(rtt), min(rtt) if rtt else -1)
""")


def _echo(net, server, client, n, tmp_path, wait=True):
    script = tmp_path / "echo.py"
    script.write_text(ECHO)
    srv = subprocess.Popen(net.command(server, [sys.executable, str(script), "serve"]))
    try:
        r = subprocess.run(net.command(client, [sys.executable, str(script), "ask", net.address(server), str(n),
                                           "wait" if wait else "now"]),
                           capture_output=True, text=True, timeout=60)
    finally:
        srv.kill()
        srv.wait()
    ok, rtt = r.stdout.split()
    return int(ok), float(rtt)


def _root_links():
    return subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout


@needs_netns
def test_hosts_reach_each_other_and_everything_goes_away(tmp_path):
    before = _root_links()
    with netns.TestNet(("a", "b")) as net:
        names = net.exists()
        assert names == sorted([net.switch, net.ns("a"), net.ns("b")])
        assert _root_links() == before  # nothing on the machine's own interfaces
        for host in ("a", "b"):
            routes = netns.ip("-n", net.ns(host), "route").stdout
            assert "default" not in routes and "224.0.0.0/4 dev eth0" in routes  # no way out; discovery multicast
        ok, _rtt = _echo(net, "b", "a", 20, tmp_path)
        assert ok == 20
        net.cut("b")
        assert _echo(net, "b", "a", 4, tmp_path, wait=False)[0] == 0
        net.restore("b")
        assert _echo(net, "b", "a", 4, tmp_path)[0] == 4
    assert net.exists() == [] and _root_links() == before


@needs_netns
def test_removed_after_a_failure_and_names_unique():
    with pytest.raises(RuntimeError, match="inside"):
        with netns.TestNet(("a",)) as net:
            with netns.TestNet(("a",)) as other:
                assert other.ns("a") != net.ns("a")
            raise RuntimeError("failure inside")
    assert net.exists() == [] and other.exists() == []


@needs_netns
def test_a_killed_runs_net_is_removed_by_the_next():
    code = ("from mems_ilc_ros import netns, os; n = netns.TestNet(('a',)).open(); print(n.ns('a'), flush=True); "
            "os.kill(os.getpid(), 9)")
    r = subprocess.run([sys.executable, "-c", code.replace("netns, os", "netns; import os")],
                       capture_output=True, text=True, timeout=60)
    left = r.stdout.split()[0]
    assert left in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert left in netns.remove_stale()
    assert left not in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout


@needs_netns
def test_the_forwarder_drops_and_delays(tmp_path):
    with netns.TestNet(("a", "b"), impaired=("b",), loss=0.2, delay_s=0.02, jitter_s=0.005) as net:
        ok, rtt = _echo(net, "b", "a", 60, tmp_path)
        counts = net.forwarder_counts("b")
    assert 0 < ok < 60            # some lost: 20 % each way
    assert rtt >= 0.030           # two passes of 20 +- 5 ms at the least
    assert counts["dropped"] > 0 and counts["frames"] >= 2 * ok


def test_bad_names_refused():
    with pytest.raises(ValueError, match="host name"):
        netns.TestNet(("A-very-long",))
    with pytest.raises(ValueError, match="not among"):
        netns.TestNet(("a",), impaired=("b",))


def test_no_udp_checksum_only_touches_ipv4_udp():
    eth = b"\xff" * 12 + b"\x08\x00"
    ip_hdr = bytes([0x45, 0, 0, 40, 0, 0, 0, 0, 64, 17, 0, 0]) + bytes(8)
    udp = b"\x1e\x61\x1e\x61\x00\x14\xab\xcd" + bytes(12)
    out = netns._no_udp_checksum(eth + ip_hdr + udp)
    assert out[40:42] == b"\x00\x00" and out[:40] == (eth + ip_hdr + udp)[:40]
    tcp = eth + ip_hdr[:9] + b"\x06" + ip_hdr[10:] + udp
    assert netns._no_udp_checksum(tcp) == tcp
