"""The service across simulated hosts and sites: the WAN relay's own cost, detect round
trips over a 20 ms / 1 % loss link, load sharing and failover of replicas, the stream.

Runs the network simulation of ``tests/netsim.py`` (network namespaces, a router per
host, a userspace relay for delay and loss: needs root). Topology::

    site a (robot)                  WAN relay                 site b (GPU site)
    robot: router, clients,  ─── 20 ms RTT, 1 % loss ───  gpu1: router, replica "gpu1"
           stream publisher      per packet, each way      gpu2: router, replica "gpu2"

Parts (``--parts``, default all):

* ``relay``: UDP round trips within a site (veth + bridge) and across the relay at 0 and
  20 ms; the measured loss at 1 %; a 77 KB request / 30 KB reply over TCP (a detect's
  shape) within a site and across the relay at 0 ms: the relay's own cost per frame.
* ``detect``: one client, one request at a time, to one replica: the round trip minus the
  service's own time (``timing.total_s``: receipt to reply), on the replica's own host
  (through its router) and from the robot across the WAN at 0 ms, 20 ms, 20 ms + 1 %.
  The target is round trip = detect + RTT + <= 2 ms: the WAN rows minus the same-host row
  minus the RTT.
* ``load``: 8 clients on 2 replicas over 20 ms / 1 %: each replica's share, round trips.
* ``failover``: the same load; SIGKILL of one replica a third into the run (then its
  restart and rejoining), then the other replica's host unplugged (its link down): every
  request answered or not, how long those in flight at the fault took, the longest pause
  in answers after it.
* ``stream``: a 30 fps stream to the 2 replicas while 4 clients load them: each frame
  processed by one replica, the missing ones dropped by a replica and counted.

    python benchmarks/wan.py                       # everything (a few minutes)
    python benchmarks/wan.py --parts relay,detect --json wan.json

Every figure is printed with the machine it ran on; nothing is asserted but that every
request was answered (exit 1 otherwise).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the rigs
import netsim  # noqa: E402
from loopback import write_demo_cameras  # noqa: E402
from netsim import NetSim  # noqa: E402

FRAME_HW = (240, 320)
PARTS = ("relay", "detect", "load", "failover", "stream")


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q / 100 * len(ordered)))]


def summary(values: list[float]) -> dict[str, float]:
    return {
        "median": statistics.median(values),
        "p90": pct(values, 90),
        "p99": pct(values, 99),
        "max": max(values),
        "n": len(values),
    }


def fmt(s: dict[str, float]) -> str:
    return (
        f"median {s['median']:7.2f}  p90 {s['p90']:7.2f}  p99 {s['p99']:7.2f}  max {s['max']:7.2f}"
    )


class Rig:
    """Sites a and b, hosts robot (a), gpu1 and gpu2 (b), the WAN relay, a router per host."""

    def __init__(self, net: NetSim, *, delay_ms: float, loss: float) -> None:
        self.net = net
        a, b = net.site("a"), net.site("b")
        self.robot, self.gpu1, self.gpu2 = (
            net.host("robot", a),
            net.host("gpu1", b),
            net.host("gpu2", b),
        )
        self.relay = net.wan(a, b, delay_ms=delay_ms, loss=loss, seed=11)
        self.replicas: dict[str, netsim.Proc] = {}

    def routers(self, lease_ms: int | None = None) -> None:
        """A router per host (``lease_ms``: their Zenoh lease; None: Zenoh's 10 s)."""
        self.net.router(self.gpu1, lease_ms=lease_ms)
        self.net.router(self.gpu2, connect=[self.gpu1], lease_ms=lease_ms)
        self.net.router(self.robot, connect=[self.gpu1, self.gpu2], lease_ms=lease_ms)

    def clients(self, host: netsim.Host, **kw: Any) -> netsim.Proc:
        args = ["clients", "--camera", "front"]
        for k, v in kw.items():
            args += [f"--{k}", str(v)]
        proc = self.net.python(host, f"clients-{host.name}", *args)
        proc.expect("ready", timeout=180)
        return proc


def run_clients(proc: netsim.Proc, timeout: float = 600) -> list[list[Any]]:
    proc.send("go")
    return json.loads(proc.expect("result ", timeout=timeout)[len("result ") :])["records"]


def part_relay(out: dict[str, Any]) -> None:
    with NetSim() as net:
        rig = Rig(net, delay_ms=0.0, loss=0.0)
        rows: dict[str, Any] = {}
        rows["udp_lan"] = summary(net.udp_ping(rig.gpu1, rig.gpu2, count=500)["rtt_ms"])
        rows["udp_relay_0ms"] = summary(net.udp_ping(rig.robot, rig.gpu1, count=500)["rtt_ms"])
        rig.relay.set(delay_ms=20.0)
        rows["udp_relay_20ms"] = summary(net.udp_ping(rig.robot, rig.gpu1, count=500)["rtt_ms"])
        rig.relay.set(delay_ms=20.0, loss=0.01)
        before = rig.relay.stats()
        lossy = net.udp_ping(rig.robot, rig.gpu1, count=3000, interval_s=0.001)
        after = rig.relay.stats()
        sent = {w: after[w]["packets"] - before[w]["packets"] for w in after}
        dropped = {w: after[w]["dropped"] - before[w]["dropped"] for w in after}
        rows["loss_1pct"] = {
            "pings_lost": lossy["lost"],
            "pings": lossy["sent"],
            "per_direction": {w: dropped[w] / max(1, sent[w]) for w in sent},
        }
        rig.relay.set(delay_ms=0.0, loss=0.0)
        shape = {"request": 77 * 1024, "reply": 30 * 1024, "count": 100}
        rows["tcp_frame_lan"] = summary(net.tcp_round_trips(rig.gpu2, rig.gpu1, **shape)["rtt_ms"])
        rows["tcp_frame_relay_0ms"] = summary(
            net.tcp_round_trips(rig.robot, rig.gpu1, **shape)["rtt_ms"]
        )
        rows["tcp_2MiB_relay_0ms"] = net.tcp_transfer(rig.robot, rig.gpu1, nbytes=2 << 20)
    out["relay"] = rows
    print("\nrelay (ms)")
    for k in ("udp_lan", "udp_relay_0ms", "udp_relay_20ms", "tcp_frame_lan", "tcp_frame_relay_0ms"):
        print(f"  {k:<22} {fmt(rows[k])}")
    loss = rows["loss_1pct"]
    print(
        f"  1 % loss: {loss['pings_lost']} of {loss['pings']} pings lost; per direction "
        + ", ".join(f"{w} {v:.2%}" for w, v in loss["per_direction"].items())
    )
    t = rows["tcp_2MiB_relay_0ms"]
    print(
        f"  2 MiB over one TCP connection through the relay: {t['seconds'] * 1e3:.0f} ms "
        f"({(2 << 20) * 8 / t['seconds'] / 1e6:.0f} Mbit/s)"
    )


def overheads(records: list[list[Any]]) -> list[float]:
    """Round trip minus the service's own time, ms, of the answered requests."""
    return [r[4] - r[5] for r in records if r[7] is None]


def part_detect(out: dict[str, Any], calibs: dict[str, Path], requests: int) -> None:
    """Rounds of 10 requests per condition, the conditions interleaved, so that the load
    others put on the machine falls on every condition alike."""
    conditions = {  # label: (client host, RTT ms, loss)
        "same host": ("gpu1", 0.0, 0.0),
        "WAN 0 ms": ("robot", 0.0, 0.0),
        "WAN 20 ms": ("robot", 20.0, 0.0),
        "WAN 20 ms, 1 % loss": ("robot", 20.0, 0.01),
    }
    records: dict[str, list[list[Any]]] = {label: [] for label in conditions}
    with NetSim() as net:
        rig = Rig(net, delay_ms=0.0, loss=0.0)
        rig.routers()
        net.serve(rig.gpu1, "gpu1", {"front": calibs["front"]})
        procs = {h: rig.clients(getattr(rig, h), clients=1) for h in ("gpu1", "robot")}
        for _ in range(max(1, requests // 10)):
            for label, (host, delay, loss) in conditions.items():
                rig.relay.set(delay_ms=delay, loss=loss)
                procs[host].send("go 10")
                result = procs[host].expect("result ", timeout=300)[len("result ") :]
                records[label] += json.loads(result)["records"]
    rows: dict[str, Any] = {}
    for label, recs in records.items():
        good = [r for r in recs if r[7] is None]
        rows[label] = {
            "overhead_ms": summary(overheads(recs)),
            "service_ms": statistics.median(r[5] for r in good),
            "errors": [r[7] for r in recs if r[7] is not None],
            "rtt_ms": conditions[label][1],
        }
    base = rows["same host"]["overhead_ms"]["median"]
    relay0 = rows["WAN 0 ms"]["overhead_ms"]["median"]
    print(
        "\ndetect, 1 client, round trip - service time (ms); service time median "
        f"{rows['same host']['service_ms']:.1f} ms"
    )
    for label, row in rows.items():
        over = overheads(records[label])
        row["extra_over_rtt_ms"] = row["overhead_ms"]["median"] - base - row["rtt_ms"]
        row["extra_over_rtt_and_relay_ms"] = row["overhead_ms"]["median"] - relay0 - row["rtt_ms"]
        within = sum(o <= base + row["rtt_ms"] + 2.0 for o in over) / len(over)
        row["share_within_rtt_plus_2ms"] = within
        print(
            f"  {label:<20} {fmt(row['overhead_ms'])} | - same host - RTT "
            f"{row['extra_over_rtt_ms']:+6.2f}, - WAN 0 ms - RTT "
            f"{row['extra_over_rtt_and_relay_ms']:+6.2f}; within +2 ms {within:4.0%}; "
            f"errors {len(row['errors'])}"
        )
    out["detect"] = rows


def replica_rig(
    net: NetSim, calibs: dict[str, Path], *, delay_ms: float, loss: float, lease_ms: int = 3000
) -> Rig:
    """The rig with its routers (the lease of docs/deployment.md's files) and replicas
    gpu1 and gpu2 of camera front."""
    rig = Rig(net, delay_ms=delay_ms, loss=loss)
    rig.routers(lease_ms)
    rig.replicas = {
        h.name: net.serve(h, h.name, {"front": calibs["front"]}, timeout=0)
        for h in (rig.gpu1, rig.gpu2)
    }
    for proc in rig.replicas.values():
        proc.expect("ready", timeout=180)
    return rig


def client_info(clients: netsim.Proc) -> dict[str, Any]:
    """``{"replicas": each live replica's counters, "attempts": the clients' attempts by
    outcome}`` (the ``clients`` role's ``info``)."""
    clients.send("info")
    return json.loads(clients.expect("info ", timeout=60)[len("info ") :])


def replica_counts(clients: netsim.Proc) -> dict[str, dict[str, int]]:
    return client_info(clients)["replicas"]


def delta(after: dict, before: dict, key: str) -> dict[str, int]:
    return {i: after[i].get(key, 0) - before.get(i, {}).get(key, 0) for i in after}


def part_load(out: dict[str, Any], calibs: dict[str, Path], per_client: int) -> None:
    """8 clients, 2 replicas, 20 ms / 1 % loss: each replica's share, the round trips."""
    with NetSim() as net:
        rig = replica_rig(net, calibs, delay_ms=20.0, loss=0.01)
        clients = rig.clients(rig.robot, clients=8, timeout=10)
        before = client_info(clients)
        clients.send(f"go {per_client}")
        records = json.loads(clients.expect("result ", timeout=900)[len("result ") :])["records"]
        after = client_info(clients)
        served = delta(after["replicas"], before["replicas"], "processed")
        retried = after["attempts"].get("timeout", 0) - before["attempts"].get("timeout", 0)
    total = sum(served.values())
    wall = max(r[3] + r[4] / 1e3 for r in records)
    row = {
        "requests": len(records),
        "errors": [r[7] for r in records if r[7] is not None],
        "served": served,
        "attempts_timed_out": retried,
        "share": {i: n / total for i, n in served.items()},
        "latency_ms": summary([r[4] for r in records if r[7] is None]),
        "service_ms": summary([r[5] for r in records if r[7] is None]),
        "requests_per_s": len(records) / wall,
    }
    out["load"] = row
    print(
        f"\nload: 8 clients x {per_client} over 20 ms / 1 %, 2 replicas: served {served} "
        f"({', '.join(f'{i} {v:.1%}' for i, v in row['share'].items())}), "
        f"{row['requests_per_s']:.1f} requests/s, errors {len(row['errors'])}, attempts "
        f"retried elsewhere after their share of the timeout {retried}\n"
        f"  round trip  {fmt(row['latency_ms'])}\n  service     {fmt(row['service_ms'])}"
    )


def takeover(records: list[list[Any]], at: float) -> dict[str, float]:
    """Around a fault at ``at`` (monotonic): the requests in flight then and how long after
    it they were answered, and the longest pause between answers after it."""
    ends = sorted(r[8] + r[4] / 1e3 for r in records)
    in_flight = [r[8] + r[4] / 1e3 - at for r in records if r[8] <= at <= r[8] + r[4] / 1e3]
    after = [e for e in ends if e >= at]
    gaps = [b - a for a, b in zip([at, *after], after)]
    return {
        "in_flight": len(in_flight),
        "in_flight_answered_within_s": max(in_flight, default=0.0),
        "longest_pause_after_s": max(gaps, default=0.0),
    }


def part_failover(out: dict[str, Any], calibs: dict[str, Path], per_client: int) -> None:
    """SIGKILL of replica gpu1 a third into the run, then its restart; then gpu2's host
    unplugged (its link down) with gpu1 back: nothing lost, how fast the others take over."""
    rows: dict[str, Any] = {}
    with NetSim() as net:
        rig = replica_rig(net, calibs, delay_ms=20.0, loss=0.01)
        clients = rig.clients(rig.robot, clients=8, timeout=10)
        for label in ("SIGKILL gpu1", "gpu2 unplugged"):
            before = replica_counts(clients)
            clients.send(f"go {per_client}")
            clients.expect(f"progress {(8 * per_client // 3) // 20 * 20}", timeout=900)
            at = time.monotonic()
            if label == "SIGKILL gpu1":
                rig.replicas["gpu1"].kill()
            else:
                net.sh(rig.gpu2.ns, "ip link set eth0 down")
            records = json.loads(clients.expect("result ", timeout=900)[len("result ") :])
            records = records["records"]
            rows[label] = {
                "requests": len(records),
                "errors": [r[7] for r in records if r[7] is not None],
                "slowest_s": max(r[4] for r in records) / 1e3,
                **takeover(records, at),
            }
            if label == "SIGKILL gpu1":  # back for the next run; the clients see it rejoin
                rows[label]["served"] = delta(replica_counts(clients), before, "processed")
                rig.replicas["gpu1"] = net.serve(rig.gpu1, "gpu1", {"front": calibs["front"]})
                t0 = time.monotonic()
                while sorted(replica_counts(clients)) != ["gpu1", "gpu2"]:
                    time.sleep(0.1)
                rows[label]["rejoined_after_ready_s"] = time.monotonic() - t0
    out["failover"] = rows
    print("\nfailover: 8 clients over 20 ms / 1 %, 2 replicas, timeout 10 s")
    for label, row in rows.items():
        print(
            f"  {label:<15} answered {row['requests'] - len(row['errors'])}/{row['requests']}; "
            f"{row['in_flight']} in flight at the fault, answered within "
            f"{row['in_flight_answered_within_s']:.2f} s; longest pause in answers after it "
            f"{row['longest_pause_after_s']:.2f} s; slowest request {row['slowest_s']:.2f} s"
        )


def part_stream(out: dict[str, Any], calibs: dict[str, Path], seconds: float) -> None:
    """A 30 fps stream from the robot to 2 replicas over 20 ms / 1 %, 4 request clients
    loading them too: each frame processed once, what is missing dropped and counted."""
    with NetSim() as net:
        rig = replica_rig(net, calibs, delay_ms=20.0, loss=0.01)
        clients = rig.clients(rig.robot, clients=4, timeout=10)
        count = int(30 * seconds)
        stream = net.python(
            rig.robot, "stream", "stream", "--camera", "front", "--count", str(count)
        )
        stream.expect("ready", timeout=180)
        before = replica_counts(clients)
        stream.send("go")
        clients.send(f"go {int(seconds * 8)}")
        got = json.loads(stream.expect("result ", timeout=900)[len("result ") :])
        clients.expect("result ", timeout=900)
        after = replica_counts(clients)
    seen = {int(k): v for k, v in got["received"].items()}
    mine = delta(after, before, "stream_frames")
    others = delta(after, before, "stream_other_replica")
    dropped = delta(after, before, "stream_dropped")
    row = {
        "published": count,
        "reached": {i: mine[i] + others[i] for i in mine},  # each replica sees every frame
        "per_replica": mine,
        "dropped": dropped,
        "answered": len(seen),
        "answered_twice": sum(1 for v in seen.values() if v > 1),
        "unaccounted": count - len(seen) - sum(dropped.values()),
    }
    out["stream"] = row
    print(
        f"\nstream: {count} frames at 30 fps + 4 request clients, 20 ms / 1 %: per replica "
        f"{mine}, answered {len(seen)} (twice: {row['answered_twice']}), dropped by the "
        f"replicas {dropped}, unaccounted {row['unaccounted']}; frames that reached each "
        f"replica {row['reached']}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated, of {PARTS}")
    p.add_argument("--requests", type=int, default=100, help="per measurement (detect)")
    p.add_argument(
        "--per-client", type=int, default=60, help="requests per client (load, failover)"
    )
    p.add_argument("--stream-s", type=float, default=10.0, help="seconds of stream at 30 fps")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    reason = netsim.unavailable()
    if reason is not None:
        print(f"cannot run the simulation here: {reason}", file=sys.stderr)
        return 2
    parts = [x.strip() for x in args.parts.split(",") if x.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        p.error(f"unknown parts {unknown}; choose from {PARTS}")
    out: dict[str, Any] = {
        "machine": f"{platform.node()} {platform.machine()}, {__import__('os').cpu_count()} CPUs",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    print(f"machine: {out['machine']}")
    with tempfile.TemporaryDirectory() as tmp:
        calibs = write_demo_cameras(Path(tmp))
        if "relay" in parts:
            part_relay(out)
        if "detect" in parts:
            part_detect(out, calibs, args.requests)
        if "load" in parts:
            part_load(out, calibs, args.per_client)
        if "failover" in parts:
            part_failover(out, calibs, args.per_client)
        if "stream" in parts:
            part_stream(out, calibs, args.stream_s)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    rows = [*out.get("detect", {}).values(), *out.get("failover", {}).values()]
    ok = all(not row["errors"] for row in [*rows, *([out["load"]] if "load" in out else [])])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
