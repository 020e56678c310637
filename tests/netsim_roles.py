"""The processes of the network simulation (:mod:`netsim`), one role each, run inside its
namespaces as ``python netsim_roles.py ROLE ...``:

* ``relay``: one WAN link: a TUN device in each of two site namespaces, every IP packet
  read from one dropped (seeded, per direction) or held for half the round-trip delay and
  written into the other; ``set`` / ``stats`` commands on stdin (JSON lines);
* ``router``: a Zenoh router (a Python session in router mode, or a JSON5 file);
* ``udp-echo``, ``udp-ping``, ``tcp-sink``, ``tcp-send``, ``tcp-reply``, ``tcp-request``:
  measurements of the links themselves (round trips, loss, retransmissions);
* ``clients``, ``stream``: detection clients and a camera stream, through
  ``spherefast_service.client.DetectorClient``.

Each prints ``ready`` when it is up and ``result {json}`` (or another tagged line) when it
has something to say; an exception ends it at once with its traceback (Zenoh's threads
would otherwise keep a failed role alive).
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import fcntl
import json
import os
import random
import socket
import struct
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

ZENOH_PORT = 7447
_CLONE_NEWNET = 0x40000000
_TUNSETIFF = 0x400454CA
_IFF_TUN, _IFF_NO_PI = 0x0001, 0x1000


def _setns(ns: str) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{ns}", os.O_RDONLY)
    try:
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns({ns}): {os.strerror(err)}")
    finally:
        os.close(fd)


def _open_tun(name: str) -> int:
    """Create TUN device ``name`` in this thread's namespace; its fd (it goes with it)."""
    fd = os.open("/dev/net/tun", os.O_RDWR)
    fcntl.ioctl(fd, _TUNSETIFF, struct.pack("16sH", name.encode(), _IFF_TUN | _IFF_NO_PI))
    return fd


class _Direction:
    """One direction of the relay: packets read from ``src`` are dropped with probability
    ``loss`` or held until ``delay_ms / 2`` after their arrival, then written to ``dst``
    (a constant delay keeps the queue in due order)."""

    def __init__(self, src: int, dst: int, rng: random.Random, settings: dict[str, float]):
        self.src, self.dst, self.rng, self.settings = src, dst, rng, settings
        self.pending: collections.deque[tuple[float, bytes]] = collections.deque()
        self.counts = {"packets": 0, "bytes": 0, "dropped": 0, "late_ms_max": 0.0}

    def read_all(self, now: float) -> None:
        """Take every packet waiting on ``src`` (non-blocking)."""
        due = now + self.settings["delay_ms"] / 2000.0
        while True:
            try:
                pkt = os.read(self.src, 65536)
            except BlockingIOError:
                return
            self.counts["packets"] += 1
            self.counts["bytes"] += len(pkt)
            if self.rng.random() < self.settings["loss"]:
                self.counts["dropped"] += 1
            else:
                self.pending.append((due, pkt))

    def write_due(self, now: float) -> float | None:
        """Write the packets that are due; when the next one is (None: none waits)."""
        while self.pending:
            due, pkt = self.pending[0]
            if due > now:
                return due
            self.pending.popleft()
            late = (now - due) * 1e3
            if late > self.counts["late_ms_max"]:
                self.counts["late_ms_max"] = late
            try:
                os.write(self.dst, pkt)
            except OSError:  # the device is going away (teardown): the packet is lost
                pass
        return None


def _role_relay(args: argparse.Namespace) -> None:
    """One thread, one poll loop over both TUN devices and stdin: no hand-over between
    threads per packet (that costs more than the forwarding itself on a busy machine)."""
    import select

    ns_a, ns_b = args.ns
    _setns(ns_a)
    fd_a = _open_tun(args.dev)
    _setns(ns_b)
    fd_b = _open_tun(args.dev)
    for fd in (fd_a, fd_b):
        os.set_blocking(fd, False)
    settings = {"delay_ms": args.delay_ms, "loss": args.loss}
    dirs = {
        "a>b": _Direction(fd_a, fd_b, random.Random(args.seed * 2 + 1), settings),
        "b>a": _Direction(fd_b, fd_a, random.Random(args.seed * 2 + 2), settings),
    }
    by_fd = {fd_a: dirs["a>b"], fd_b: dirs["b>a"]}
    poller = select.poll()
    for fd in (fd_a, fd_b, 0):
        poller.register(fd, select.POLLIN)
    stdin = os.fdopen(0, "r", buffering=1)
    print("ready", flush=True)
    next_due: float | None = None
    while True:
        timeout_ms = None if next_due is None else max(0.0, (next_due - time.monotonic()) * 1e3)
        for fd, _ in poller.poll(timeout_ms):
            if fd == 0:  # a command from NetSim; EOF (the parent gone) ends the relay
                line = stdin.readline()
                if not line:
                    return
                cmd = json.loads(line)
                if "set" in cmd:
                    settings.update({k: float(v) for k, v in cmd["set"].items()})
                    print("set " + json.dumps(settings), flush=True)
                if "stats" in cmd:
                    print("stats " + json.dumps({k: d.counts for k, d in dirs.items()}), flush=True)
            else:
                by_fd[fd].read_all(time.monotonic())
        now = time.monotonic()
        dues = [d for d in (way.write_due(now) for way in dirs.values()) if d is not None]
        next_due = min(dues) if dues else None


def _role_router(args: argparse.Namespace) -> None:
    import zenoh

    if args.config:  # a router configuration file, used as it is
        conf = zenoh.Config.from_file(args.config)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("scouting/multicast/enabled", "false")
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.lease_ms:
        conf.insert_json5("transport/link/tx/lease", str(args.lease_ms))
    session = zenoh.open(conf)
    print("ready", flush=True)
    for line in sys.stdin:  # EOF (the parent gone) ends the router; SIGTERM kills it
        if line.strip() == "routers":
            print("routers " + json.dumps(sorted(map(str, session.info.routers_zid()))), flush=True)
    session.close()


def _split(addr: str) -> tuple[str, int]:
    host, port = addr.rsplit(":", 1)
    return host, int(port)


def _role_udp_echo(args: argparse.Namespace) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(_split(args.bind))
    print("ready", flush=True)
    while True:
        data, peer = s.recvfrom(65536)
        s.sendto(data, peer)


def _role_udp_ping(args: argparse.Namespace) -> None:
    """Send ``count`` datagrams every ``interval`` s (not waiting for the echoes, so a
    long round trip does not slow the run), match echoes by number; lost: no echo
    within ``wait`` s of the last send."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect(_split(args.to))
    s.settimeout(0.05)
    sent: dict[int, float] = {}
    rtts: dict[int, float] = {}
    done = threading.Event()

    def receive() -> None:
        while not done.is_set():
            try:
                got = s.recv(65536)
            except TimeoutError:
                continue
            (i,) = struct.unpack_from("<Q", got)
            if i in sent and i not in rtts:
                rtts[i] = (time.perf_counter() - sent[i]) * 1e3

    rx = threading.Thread(target=receive)
    rx.start()
    for i in range(args.count):
        sent[i] = time.perf_counter()
        s.send(struct.pack("<Q", i).ljust(args.size, b"\0"))
        time.sleep(args.interval)
    end = time.monotonic() + args.wait
    while len(rtts) < args.count and time.monotonic() < end:
        time.sleep(0.01)
    done.set()
    rx.join()
    result = {"rtt_ms": [rtts[i] for i in sorted(rtts)], "lost": args.count - len(rtts)}
    print("result " + json.dumps({**result, "sent": args.count}), flush=True)


def _retransmitted_segments() -> int:
    lines = Path("/proc/net/snmp").read_text().splitlines()
    tcp = [ln.split()[1:] for ln in lines if ln.startswith("Tcp:")]
    return int(dict(zip(tcp[0], tcp[1]))["RetransSegs"])


def _role_tcp_sink(args: argparse.Namespace) -> None:
    srv = socket.create_server(_split(args.bind))
    print("ready", flush=True)
    conn, _ = srv.accept()
    received = 0
    while chunk := conn.recv(1 << 20):
        received += len(chunk)
    conn.close()
    print("result " + json.dumps({"received": received}), flush=True)


def _role_tcp_send(args: argparse.Namespace) -> None:
    before = _retransmitted_segments()
    block = os.urandom(1 << 16)
    t0 = time.perf_counter()
    conn = socket.create_connection(_split(args.to), timeout=60)
    left = args.bytes
    while left > 0:
        left -= conn.send(block[: min(left, len(block))])
    conn.shutdown(socket.SHUT_WR)
    conn.recv(1)  # the sink closes once it has every byte
    seconds = time.perf_counter() - t0
    conn.close()
    print(
        "result "
        + json.dumps({"seconds": seconds, "retransmits": _retransmitted_segments() - before}),
        flush=True,
    )


def _recv_exactly(conn: socket.socket, n: int) -> bytes:
    parts, left = [], n
    while left:
        chunk = conn.recv(min(left, 1 << 20))
        if not chunk:
            raise ConnectionError("the peer closed the connection")
        parts.append(chunk)
        left -= len(chunk)
    return b"".join(parts)


_RR_HEADER = struct.Struct("<II")  # request bytes that follow, reply bytes wanted


def _role_tcp_reply(args: argparse.Namespace) -> None:
    srv = socket.create_server(_split(args.bind))
    print("ready", flush=True)
    conn, _ = srv.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    while True:
        try:
            size, want = _RR_HEADER.unpack(_recv_exactly(conn, _RR_HEADER.size))
            _recv_exactly(conn, size)
        except ConnectionError:
            return
        conn.sendall(bytes(want))


def _role_tcp_request(args: argparse.Namespace) -> None:
    conn = socket.create_connection(_split(args.to), timeout=60)
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    payload = _RR_HEADER.pack(args.request, args.reply) + os.urandom(args.request)
    rtts = []
    for _ in range(args.count):
        t0 = time.perf_counter()
        conn.sendall(payload)
        _recv_exactly(conn, args.reply)
        rtts.append((time.perf_counter() - t0) * 1e3)
        time.sleep(0.01)
    conn.close()
    print("result " + json.dumps({"rtt_ms": rtts}), flush=True)


def _role_clients(args: argparse.Namespace) -> None:
    """``--clients`` detect clients (one Zenoh session each, one request in flight). Prints
    ``ready``; then per ``go [N]`` line on stdin, a round: each client sends ``N``
    (``--requests``) frames of ``--frames`` seeded noise images; ``progress K`` every 20
    answers, then ``result {...}``: one record per request ``[client, request, frame,
    start_s, latency_ms, service_ms, keypoints, error, start]`` (``start``: the system's
    monotonic clock, comparable across processes). ``info`` prints ``info {"replicas":
    {instance: counters}, "attempts": {outcome: n}}``: each live replica's counters and
    the clients' attempts (``sent``, ``answered``, ``timeout``, ...)."""
    from loopback import noise_frame

    from spherefast_service.client import DetectorClient

    h, w = (int(v) for v in args.size.split("x"))
    frames = [noise_frame((h, w), 1000 + k) for k in range(args.frames)]
    how: dict[str, Any] = (
        {"connect": None, "zenoh_config": args.zenoh_config}
        if args.zenoh_config
        else {"connect": args.connect, "mode": "client"}
    )
    clients = [DetectorClient(timeout=args.timeout, **how) for _ in range(args.clients)]
    for c in clients:  # connected and routed before the clock starts
        c.detect(args.camera, frames[0], timeout=60)
    print("ready", flush=True)
    for line in sys.stdin:  # "go [N]": a round of N requests per client; "info"; EOF ends
        word, *n = line.split()
        if word == "info":  # each live replica's counters, the clients' attempts by outcome
            who = clients[0].replicas(args.camera)
            stats = {i: clients[0].info(args.camera, instance=i)["stats"] for i in who}
            attempts: collections.Counter[str] = collections.Counter()
            for c in clients:
                for counts in c._dispatcher.counts.values():
                    attempts.update(counts)
            print("info " + json.dumps({"replicas": stats, "attempts": attempts}), flush=True)
            continue
        assert word == "go", line
        _clients_round(args, clients, frames, int(n[0]) if n else args.requests)
    for c in clients:
        c.close()


def _clients_round(
    args: argparse.Namespace, clients: list[Any], frames: list[bytes], n: int
) -> None:
    from spherefast_service.client import ServiceError

    records: list[list[Any]] = []
    lock = threading.Lock()
    t_go = time.perf_counter()

    def run(k: int) -> None:
        for i in range(n):
            f = (k + i) % len(frames)
            t0 = time.perf_counter()
            try:
                kps = clients[k].detect(args.camera, frames[f])
                rec = [len(kps), None, 1e3 * kps.timing.get("total_s", 0.0)]
            except ServiceError as exc:
                rec = [-1, f"{type(exc).__name__}: {exc}", 0.0]
            dt = (time.perf_counter() - t0) * 1e3
            with lock:
                records.append([k, i, f, t0 - t_go, dt, rec[2], rec[0], rec[1], t0])
                if len(records) % 20 == 0:
                    print(f"progress {len(records)}", flush=True)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(args.clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print("result " + json.dumps({"records": records}), flush=True)


def _role_stream(args: argparse.Namespace) -> None:
    """Publish ``--count`` frames at ``--fps`` (sequence 0..count-1) and count the
    keypoints that come back, by sequence. Prints ``ready``, waits for ``go``, then
    ``result {"published": n, "received": {sequence: times}}``."""
    from loopback import noise_frame

    from spherefast_service.client import DetectorClient

    h, w = (int(v) for v in args.size.split("x"))
    image = noise_frame((h, w), 7)
    got: collections.Counter[int] = collections.Counter()
    lock = threading.Lock()

    def on_keypoints(kps: Any) -> None:
        with lock:
            got[int(kps.sequence)] += 1

    with DetectorClient(args.connect, mode="client") as c, c.subscribe(args.camera, on_keypoints):
        c.detect(args.camera, image, timeout=60)  # the network is up end to end
        print("ready", flush=True)
        assert sys.stdin.readline().strip() == "go"
        t0 = time.perf_counter()
        for seq in range(args.count):
            c.publish(args.camera, image, sequence=seq)
            time.sleep(max(0.0, t0 + (seq + 1) / args.fps - time.perf_counter()))
        time.sleep(args.linger)
    with lock:
        print("result " + json.dumps({"published": args.count, "received": got}), flush=True)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="roles of the network simulation")
    sub = p.add_subparsers(dest="role", required=True)
    r = sub.add_parser("relay")
    r.add_argument("--ns", nargs=2, required=True)
    r.add_argument("--dev", required=True)
    r.add_argument("--delay-ms", type=float, default=0.0)
    r.add_argument("--loss", type=float, default=0.0)
    r.add_argument("--seed", type=int, default=0)
    r = sub.add_parser("router")
    r.add_argument("--config", help="a Zenoh JSON5 file (mode router), used as it is")
    r.add_argument("--listen", nargs="+", default=[])
    r.add_argument("--connect", action="append", default=[])
    r.add_argument("--lease-ms", type=int)
    sub.add_parser("udp-echo").add_argument("--bind", required=True)
    r = sub.add_parser("udp-ping")
    r.add_argument("--to", required=True)
    r.add_argument("--count", type=int, default=200)
    r.add_argument("--interval", type=float, default=0.005)
    r.add_argument("--size", type=int, default=64)
    r.add_argument("--wait", type=float, default=0.5, help="seconds before a ping is lost")
    sub.add_parser("tcp-sink").add_argument("--bind", required=True)
    r = sub.add_parser("tcp-send")
    r.add_argument("--to", required=True)
    r.add_argument("--bytes", type=int, required=True)
    sub.add_parser("tcp-reply").add_argument("--bind", required=True)
    r = sub.add_parser("tcp-request")
    r.add_argument("--to", required=True)
    r.add_argument("--request", type=int, required=True)
    r.add_argument("--reply", type=int, required=True)
    r.add_argument("--count", type=int, default=50)
    r = sub.add_parser("clients")
    r.add_argument("--connect", default=f"tcp/127.0.0.1:{ZENOH_PORT}")
    r.add_argument("--camera", required=True)
    r.add_argument("--clients", type=int, default=8)
    r.add_argument("--requests", type=int, default=20, help="per client")
    r.add_argument("--frames", type=int, default=4)
    r.add_argument("--size", default="240x320", help="HxW")
    r.add_argument("--timeout", type=float, default=5.0)
    r.add_argument("--zenoh-config", help="a Zenoh JSON5 file instead of --connect")
    r = sub.add_parser("stream")
    r.add_argument("--connect", default=f"tcp/127.0.0.1:{ZENOH_PORT}")
    r.add_argument("--camera", required=True)
    r.add_argument("--count", type=int, default=60)
    r.add_argument("--fps", type=float, default=30.0)
    r.add_argument("--size", default="240x320", help="HxW")
    r.add_argument("--linger", type=float, default=2.0, help="seconds to wait for results")
    args = p.parse_args(argv)
    roles = {
        "relay": _role_relay,
        "router": _role_router,
        "udp-echo": _role_udp_echo,
        "udp-ping": _role_udp_ping,
        "tcp-sink": _role_tcp_sink,
        "tcp-send": _role_tcp_send,
        "tcp-reply": _role_tcp_reply,
        "tcp-request": _role_tcp_request,
        "clients": _role_clients,
        "stream": _role_stream,
    }
    try:
        roles[args.role](args)
    except BaseException:  # say why, and exit at once: Zenoh's threads would keep it alive
        traceback.print_exc()
        sys.stderr.flush()
        os._exit(1)
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
