"""The simulated multi-host network (``tests/netsim.py``): that its WAN relay gives the
configured delay and loss, that TCP sees the loss, that hosts are isolated (addresses,
shared memory), that everything is torn down, and that the service works across sites
through one Zenoh router per host.

Needs root and ``ip netns`` (the development machines and CI have both); skipped with
the reason elsewhere. Timings are printed (``-s``), never asserted, except that a
delayed link is not faster than its delay.
"""

from __future__ import annotations

import collections
import json
import signal
import statistics
import subprocess
from pathlib import Path

import netsim
import pytest
from loopback import write_demo_cameras
from netsim import NetSim

REASON = netsim.unavailable()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"no network simulation: {REASON}")


def namespaces() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


@pytest.fixture
def two_sites():
    with NetSim() as net:
        a, b = net.site("a"), net.site("b")
        hosts = net.host("robot", a), net.host("gpu1", b), net.host("gpu2", b)
        relay = net.wan(a, b, delay_ms=20.0, loss=0.01, seed=3)
        yield net, relay, hosts


def test_relay_gives_the_configured_round_trip_and_loss(two_sites):
    net, relay, (robot, gpu1, _) = two_sites
    result = net.udp_ping(robot, gpu1, count=500, interval_s=0.002)
    stats = relay.stats()
    rtt = result["rtt_ms"]
    print(
        f"\nWAN 20 ms / 1 %: RTT median {statistics.median(rtt):.2f} ms, min {min(rtt):.2f}, "
        f"max {max(rtt):.2f}; lost {result['lost']} of 500; relay {stats}"
    )
    assert min(rtt) >= 20.0  # half the delay each way, never less
    assert statistics.median(rtt) < 40.0  # and not twice it
    # Only the pings cross the WAN (no IPv6 chatter), so every lost ping is one packet the
    # relay dropped, in one direction or the other (a dropped request has no reply).
    dropped = stats["a>b"]["dropped"] + stats["b>a"]["dropped"]
    assert result["lost"] == dropped
    assert stats["a>b"]["packets"] == 500
    assert stats["b>a"]["packets"] == 500 - stats["a>b"]["dropped"]
    for way in ("a>b", "b>a"):  # 1 % of each direction's packets (binomial, n ~ 500)
        assert 1 <= stats[way]["dropped"] <= 12, stats


def test_tcp_over_the_relay_retransmits_the_lost_segments_and_delivers_every_byte(two_sites):
    net, relay, (robot, gpu1, _) = two_sites
    lossy = net.tcp_transfer(robot, gpu1, nbytes=2 << 20)
    relay.set(loss=0.0)
    clean = net.tcp_transfer(robot, gpu1, nbytes=2 << 20)
    print(f"\n2 MiB over 20 ms: 1 % loss {lossy}, no loss {clean}")
    assert lossy["received"] == clean["received"] == 2 << 20
    assert lossy["retransmits"] > 0  # TCP saw the drops (packet-level loss)


def test_traffic_within_a_site_stays_off_the_wan(two_sites):
    net, relay, (_, gpu1, gpu2) = two_sites
    before = relay.stats()
    lan = net.udp_ping(gpu1, gpu2, count=100)
    after = relay.stats()
    print(f"\nLAN RTT median {statistics.median(lan['rtt_ms']):.3f} ms")
    assert lan["lost"] == 0
    assert after == before


def test_each_host_has_its_own_addresses_and_shared_memory(two_sites):
    net, _, (robot, gpu1, _) = two_sites
    addrs = net.sh(robot.ns, "ip -4 -o addr show")
    assert "10.77.1.2/24" in addrs and "127.0.0.1/8" in addrs and "10.77.2." not in addrs
    write = net.spawn(robot, "shm-write", ["sh", "-c", "echo hi > /dev/shm/sfsim-probe"])
    assert write.proc.wait(10) == 0
    same = net.spawn(robot, "shm-same", ["cat", "/dev/shm/sfsim-probe"])
    other = net.spawn(gpu1, "shm-other", ["ls", "/dev/shm"])
    assert same.proc.wait(10) == 0 and other.proc.wait(10) == 0
    assert same.tail().strip() == "hi"
    assert "sfsim-probe" not in other.tail()
    assert not Path("/dev/shm/sfsim-probe").exists()  # nor on the real host


def test_everything_is_removed_on_close_even_after_a_failure():
    before = namespaces()
    with pytest.raises(RuntimeError, match="boom"), NetSim() as net:
        a, b = net.site("a"), net.site("b")
        host = net.host("h", a)
        net.wan(a, b, delay_ms=1.0, loss=0.0)
        sleeper = net.spawn(host, "sleeper", ["sleep", "600"])
        made = namespaces() - before
        assert len(made) == 3 and all(ns.startswith(net.tag) for ns in made)
        raise RuntimeError("boom")
    assert namespaces() <= before
    assert sleeper.proc.poll() == -signal.SIGKILL
    assert all(p.proc.poll() is not None for p in net.procs)
    assert not (Path("/dev/shm") / net.tag).exists()


def test_namespaces_left_by_a_killed_run_are_removed():
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = f"{netsim.NS_PREFIX}{dead.pid}-0-sa"
    subprocess.run(["ip", "netns", "add", stale], check=True)
    try:
        assert stale in netsim.remove_stale_namespaces()
        assert stale not in namespaces()
    finally:
        subprocess.run(["ip", "netns", "del", stale], capture_output=True)


# The service across sites ------------------------------------------------------------


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    return write_demo_cameras(tmp_path_factory.mktemp("calib"))


# The deployment topologies of docs/deployment.md, from its configuration files -------

DEPLOYMENT = Path(__file__).resolve().parents[1] / "docs" / "deployment"


def detect_once(net: NetSim, host, config: Path) -> list:
    """One client on ``host`` with the Zenoh file ``config``: its 2 request records."""
    c = net.python(
        host, f"client-{host.name}", "clients", "--camera", "front", "--clients", "1",
        "--requests", "2", "--zenoh-config", str(config),
    )  # fmt: skip
    c.expect("ready", timeout=120)
    c.send("go")
    return json.loads(c.expect("result ", timeout=60)[len("result ") :])["records"]


def test_one_host_config_as_documented(calibs):
    with NetSim() as net:  # one namespace: its own 127.0.0.1:7447, whatever else runs here
        host = net.host("robot", net.site("a"))
        net.serve(
            host, "local", {"front": calibs["front"]}, zenoh_config=DEPLOYMENT / "one-host.json5"
        )
        c = net.python(
            host, "client", "clients", "--camera", "front", "--clients", "1", "--requests", "2"
        )
        c.expect("ready", timeout=120)
        c.send("go")
        records = json.loads(c.expect("result ", timeout=60)[len("result ") :])["records"]
        assert [r[7] for r in records] == [None, None] and records[0][6] > 0


def test_robot_and_gpu_server_configs_as_documented(calibs):
    with NetSim() as net:
        a, b = net.site("a"), net.site("b")
        robot, gpu = net.host("robot", a), net.host("gpu", b)
        assert (robot.ip, gpu.ip) == ("10.77.1.2", "10.77.2.2")  # the files' addresses
        relay = net.wan(a, b, delay_ms=4.0, loss=0.0)
        net.serve(
            gpu, "gpu", {"front": calibs["front"]}, zenoh_config=DEPLOYMENT / "gpu-server.json5"
        )
        records = detect_once(net, robot, DEPLOYMENT / "robot.json5")
        assert [r[7] for r in records] == [None, None] and records[0][6] > 0
        assert relay.stats()["a>b"]["bytes"] > 3 * 240 * 320  # warm-up + 2 frames crossed


def test_fleet_of_sites_with_routers_configs_as_documented(calibs):
    """Two robot sites and a GPU site with two replicas, a router on every host, every
    process on its host's router: both robots' requests answered across the WAN."""
    with NetSim() as net:
        sa, sb, sc = net.site("a"), net.site("b"), net.site("c")
        robot1, gpu1, gpu2 = net.host("robot1", sa), net.host("gpu1", sb), net.host("gpu2", sb)
        robot2 = net.host("robot2", sc)
        assert (gpu1.ip, gpu2.ip) == ("10.77.2.2", "10.77.2.3")  # the files' addresses
        wan_a = net.wan(sa, sb, delay_ms=10.0, loss=0.0)
        wan_c = net.wan(sc, sb, delay_ms=10.0, loss=0.0)
        net.router(gpu1, config=DEPLOYMENT / "router-gpu1.json5")
        net.router(gpu2, config=DEPLOYMENT / "router-gpu2.json5")
        for robot in (robot1, robot2):
            net.router(robot, config=DEPLOYMENT / "router-site.json5")
        local = DEPLOYMENT / "local-client.json5"
        replicas = [
            net.serve(h, h.name, {"front": calibs["front"]}, zenoh_config=local, timeout=0)
            for h in (gpu1, gpu2)
        ]
        for replica in replicas:
            replica.expect("ready", timeout=120)
        for robot, wan in ((robot1, wan_a), (robot2, wan_c)):
            records = detect_once(net, robot, local)
            assert [r[7] for r in records] == [None, None] and records[0][6] > 0
            assert wan.stats()["a>b"]["bytes"] > 3 * 240 * 320


def test_replicas_across_sites_share_the_load_stream_once_and_survive_a_sigkill(two_sites, calibs):
    """3 hosts, 2 replicas of one camera on site b, 8 clients and a 30 fps stream on site
    a, 20 ms / 1 % loss between: each replica serves 40-60 % of the requests; each stream
    frame is processed by one replica, drops counted; SIGKILL of a replica mid-load
    loses no request (all answered within their timeout, none an error)."""
    net, relay, (robot, gpu1, gpu2) = two_sites
    net.router(gpu1)
    net.router(gpu2, connect=[gpu1])
    net.router(robot, connect=[gpu1, gpu2])
    victim = net.serve(gpu1, "gpu1", {"front": calibs["front"]}, timeout=0)
    other = net.serve(gpu2, "gpu2", {"front": calibs["front"]}, timeout=0)
    for replica in (victim, other):  # started side by side
        replica.expect("ready", timeout=120)
    clients = net.python(robot, "clients", "clients", "--camera", "front", "--timeout", "10")
    clients.expect("ready", timeout=120)

    def info() -> dict:
        clients.send("info")
        return json.loads(clients.expect("info ", timeout=30)[len("info ") :])

    start = info()
    before = start["replicas"]
    assert sorted(before) == ["gpu1", "gpu2"]
    wan_before = relay.stats()
    clients.send("go 10")
    shared = json.loads(clients.expect("result ", timeout=300)[len("result ") :])["records"]
    end = info()
    after = end["replicas"]
    # a counter appears on its first count: a replica the warm-up detect missed has none
    served = {i: after[i].get("processed", 0) - before[i].get("processed", 0) for i in after}
    assert [r[7] for r in shared if r[7] is not None] == []
    # Each request to one replica; one that took longer than its share of the timeout
    # (a TCP repair on this loaded machine) was asked of the other too: done twice,
    # answered once.
    again = end["attempts"].get("timeout", 0) - start["attempts"].get("timeout", 0)
    assert 80 <= sum(served.values()) <= 80 + again, (served, again)
    assert 0.4 <= served["gpu1"] / sum(served.values()) <= 0.6, served
    by_frame = collections.defaultdict(set)
    for r in shared:
        by_frame[r[2]].add(r[6])
    assert all(len(counts) == 1 for counts in by_frame.values()), by_frame  # alike
    crossed = relay.stats()["a>b"]["bytes"] - wan_before["a>b"]["bytes"]
    assert crossed > 80 * 240 * 320  # every frame through the relay: no shared memory
    over = sorted(r[4] - r[5] for r in shared)

    stream = net.python(robot, "stream", "stream", "--camera", "front", "--count", "60")
    stream.expect("ready", timeout=120)
    stream.send("go")
    got = json.loads(stream.expect("result ", timeout=120)[len("result ") :])
    seen = {int(k): v for k, v in got["received"].items()}
    st = info()["replicas"]
    mine = {i: st[i].get("stream_frames", 0) - after[i].get("stream_frames", 0) for i in st}
    dropped = sum(st[i].get("stream_dropped", 0) - after[i].get("stream_dropped", 0) for i in st)
    assert all(n == 1 for n in seen.values()), seen  # never processed twice
    assert sum(mine.values()) == 60 and min(mine.values()) > 0, mine  # each frame once
    assert len(seen) == 60 - dropped  # what is missing was dropped by a replica, counted

    clients.send("go 15")
    clients.expect("progress 40", timeout=300)
    victim.kill(signal.SIGKILL)
    records = json.loads(clients.expect("result ", timeout=300)[len("result ") :])["records"]
    assert len(records) == 120 and [r[7] for r in records if r[7] is not None] == []
    late = max(r[4] for r in records) / 1e3
    assert late < 10.0  # every request answered within its timeout
    print(
        f"\nround trip - service time median {statistics.median(over):.1f} ms, max "
        f"{over[-1]:.1f} ms; share {served}; stream: 60 frames, {mine} per replica, {dropped} dropped; "
        f"after the SIGKILL all 120 answered, slowest {late:.2f} s; relay {relay.stats()}"
    )
