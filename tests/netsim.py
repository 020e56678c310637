"""A multi-host network on one machine: network namespaces, a LAN per site, a lossy,
delayed WAN between sites, and a Zenoh router per host.

Used by ``tests/test_netsim.py`` and ``benchmarks/wan.py`` (which puts this folder on
``sys.path``). Not part of the installed packages. Needs root (``ip netns``, veth pairs,
``/dev/net/tun``); :func:`unavailable` says why not where it cannot run.

Layout (``NetSim`` builds it; every name and address lives only inside its namespaces)::

      host ns "robot"                site ns "a"                      site ns "b"              host ns "gpu1"
    ┌───────────────┐          ┌─────────────────┐   relay    ┌─────────────────┐          ┌───────────────┐
    │ eth0 10.77.1.2├─veth─────┤ br0 10.77.1.1   │  process   │   br0 10.77.2.1 ├─────veth─┤eth0 10.77.2.2 │
    │ lo 127.0.0.1  │          │ wan0 (TUN) ─────┼─ delay, ───┼───── wan0 (TUN) │          │               │
    └───────────────┘          └─────────────────┘   loss     └─────────────────┘          └───────────────┘

A site namespace is the site's switch and gateway: a bridge with the site's /24 and IP
forwarding on. Hosts of one site talk over the bridge at veth speed; traffic to another
site is routed into a TUN device, read by a **relay** process (one per WAN link), held for
the one-way delay, dropped with the configured probability (a seeded RNG, per direction)
and written into the other site's TUN device. The loss is per IP packet, so TCP (Zenoh's
transport) sees real segment loss and retransmits. The kernel of the development machines
has no ``netem`` qdisc, hence the userspace relay. Each namespace's ``lo`` is up, so a
host's own processes talk to its router on ``127.0.0.1`` as on a real machine, and each
host has its own ``/dev/shm`` (a folder bind-mounted there for its processes): Zenoh's
shared-memory transport works between the processes of one host, as on a real machine,
but cannot carry a frame across "hosts" behind the network's back.

Every process is started in its own process group and killed (group by group) on
:meth:`NetSim.close`, then the namespaces are deleted; namespaces left by a run that was
killed outright (their creator's pid is gone) are deleted by the next ``NetSim``.

The processes run inside the namespaces (the relay, routers, measurements, detection
clients) are the roles of :mod:`netsim_roles`.
"""

from __future__ import annotations

import itertools
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from netsim_roles import ZENOH_PORT
from procs import PumpedProcess

#: The entry point of the processes started in the namespaces (relay, router, ...).
ROLES = Path(__file__).resolve().with_name("netsim_roles.py")
#: Every namespace this module creates is named ``<NS_PREFIX><pid>-<n>-<name>``.
NS_PREFIX = "sfsim"
_counter = itertools.count()


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def unavailable() -> str | None:
    """Why the simulation cannot run here (a sentence), or None when it can."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if shutil.which("ip") is None:
        return "the 'ip' command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    if not os.path.exists("/dev/net/tun"):
        return "/dev/net/tun is missing (the WAN relay needs TUN devices)"
    name = f"{NS_PREFIX}{os.getpid()}-probe"
    try:
        made = _ip("netns", "add", name, check=False)
        if made.returncode != 0:
            return f"'ip netns add' failed: {made.stderr.strip()}"
        link = _ip(
            "-n", name, "link", "add", "p0", "type", "veth", "peer", "name", "p1", check=False
        )
        if link.returncode != 0:
            return f"veth pairs cannot be created: {link.stderr.strip()}"
    finally:
        _ip("netns", "del", name, check=False)
    return None


def remove_stale_namespaces() -> list[str]:
    """Delete the namespaces of earlier runs whose creating process is gone; their names."""
    out = _ip("netns", "list", check=False).stdout.split()
    gone = []
    for ns in out:
        if not ns.startswith(NS_PREFIX):
            continue
        pid_text = ns[len(NS_PREFIX) :].split("-", 1)[0]
        if pid_text.isdigit() and not Path(f"/proc/{pid_text}").exists():
            _kill_namespace_pids(ns)
            _ip("netns", "del", ns, check=False)
            gone.append(ns)
    for folder in Path("/dev/shm").glob(f"{NS_PREFIX}*"):
        pid_text = folder.name[len(NS_PREFIX) :].split("-", 1)[0]
        if pid_text.isdigit() and not Path(f"/proc/{pid_text}").exists():
            shutil.rmtree(folder, ignore_errors=True)
    return gone


def _kill_namespace_pids(ns: str) -> None:
    pids = _ip("netns", "pids", ns, check=False).stdout.split()
    for pid in pids:
        try:
            os.kill(int(pid), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass


# Processes ----------------------------------------------------------------------------


class Proc(PumpedProcess):
    """A process started by :class:`NetSim`, in its own process group.

    Its stdout and stderr are pumped into :attr:`lines` (a queue; None at EOF) and kept in
    :attr:`output`, so the pipe never fills.
    """

    def __init__(self, name: str, argv: Sequence[str], *, env: dict[str, str] | None = None):
        self.name = name
        self.argv = list(argv)
        super().__init__(
            self.argv, name=name, stdin=subprocess.PIPE, env=env, start_new_session=True
        )

    def expect(self, prefix: str, timeout: float = 60.0) -> str:
        """The next output line that starts with ``prefix`` (others are skipped).

        Raises:
            RuntimeError: the process ended first, or printed no such line in time.
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(
                    f"{self.name}: no line {prefix!r} after {timeout} s:\n{self.tail()}"
                ) from None
            if line is None:
                raise RuntimeError(
                    f"{self.name} exited with {self.proc.wait()} before {prefix!r}:\n{self.tail()}"
                )
            if line.startswith(prefix):
                return line.rstrip("\n")

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def tail(self, n: int = 40) -> str:
        return "".join(self.output[-n:])

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Signal the process group (the process and anything it started)."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        """Send ``sig``; SIGKILL the group if it has not exited after ``timeout``."""
        self.kill(sig)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill(signal.SIGKILL)
            return self.proc.wait(timeout)


# Topology -----------------------------------------------------------------------------


@dataclass
class Site:
    """A site: its namespace (switch and gateway) and subnet ``10.77.<index>.0/24``."""

    name: str
    ns: str
    index: int
    hosts: list[Host] = field(default_factory=list)

    @property
    def subnet(self) -> str:
        return f"10.77.{self.index}.0/24"

    @property
    def gateway(self) -> str:
        return f"10.77.{self.index}.1"


@dataclass
class Host:
    """A host: its namespace and address on its site's LAN."""

    name: str
    ns: str
    ip: str
    site: Site

    def endpoint(self, port: int = ZENOH_PORT) -> str:
        """The Zenoh TCP endpoint of this host's address."""
        return f"tcp/{self.ip}:{port}"


@dataclass
class Relay:
    """One WAN link between two sites: the relay process and its settings."""

    a: Site
    b: Site
    proc: Proc
    delay_ms: float
    loss: float

    def set(self, *, delay_ms: float | None = None, loss: float | None = None) -> None:
        """Change the link's round-trip delay or its loss while it runs."""
        if delay_ms is not None:
            self.delay_ms = delay_ms
        if loss is not None:
            self.loss = loss
        self.proc.send(json.dumps({"set": {"delay_ms": self.delay_ms, "loss": self.loss}}))
        self.proc.expect("set ", timeout=10)

    def stats(self) -> dict[str, Any]:
        """Per direction (``a>b``, ``b>a``): packets and bytes in, packets dropped."""
        self.proc.send(json.dumps({"stats": True}))
        return json.loads(self.proc.expect("stats ", timeout=10)[len("stats ") :])


class NetSim:
    """Build sites, hosts and WAN links; start processes in them; tear it all down.

    A context manager. Every namespace, link and process it makes is removed by
    :meth:`close` (also on ``with`` exit and at interpreter exit), whatever happened.

    Example:
        >>> with NetSim() as net:  # doctest: +SKIP
        ...     a, b = net.site("a"), net.site("b")
        ...     robot, gpu = net.host("robot", a), net.host("gpu", b)
        ...     net.wan(a, b, delay_ms=20, loss=0.01)
        ...     net.router(gpu); net.router(robot, connect=[gpu])
    """

    def __init__(self) -> None:
        reason = unavailable()
        if reason is not None:
            raise RuntimeError(f"the network simulation cannot run here: {reason}")
        remove_stale_namespaces()
        self.tag = f"{NS_PREFIX}{os.getpid()}-{next(_counter)}"
        self._shm = Path("/dev/shm") / self.tag
        self.sites: dict[str, Site] = {}
        self.hosts: dict[str, Host] = {}
        self.relays: list[Relay] = []
        self.procs: list[Proc] = []
        self._namespaces: list[str] = []
        self._closed = False
        import atexit

        atexit.register(self.close)

    def __enter__(self) -> NetSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _netns(self, name: str) -> str:
        ns = f"{self.tag}-{name}"
        _ip("netns", "add", ns)
        self._namespaces.append(ns)
        self.sh(ns, "ip link set lo up")
        # No IPv6 (router solicitations and the like would cross the WAN and take its
        # seeded losses); no reverse-path filter in the way of the routed TUN traffic.
        self.sh(ns, "sysctl -qw net.ipv6.conf.all.disable_ipv6=1 net.ipv4.conf.all.rp_filter=0")
        return ns

    @staticmethod
    def sh(ns: str, command: str) -> str:
        """Run ``command`` (split on spaces) in namespace ``ns``; its stdout.

        Raises:
            RuntimeError: with the command's stderr, when it fails.
        """
        done = subprocess.run(
            ["ip", "netns", "exec", ns, *command.split()],
            capture_output=True,
            text=True,
            timeout=30,
        )
        if done.returncode != 0:
            raise RuntimeError(f"[{ns}] {command}: {done.stderr.strip()}")
        return done.stdout

    def site(self, name: str) -> Site:
        """A new site: a namespace with bridge ``br0`` as its LAN and gateway."""
        site = Site(name, self._netns(f"s{name}"), index=len(self.sites) + 1)
        self.sh(site.ns, "ip link add br0 type bridge")
        self.sh(site.ns, f"ip addr add {site.gateway}/24 dev br0")
        self.sh(site.ns, "ip link set br0 up")
        self.sh(site.ns, "sysctl -qw net.ipv4.ip_forward=1")
        self.sites[name] = site
        return site

    def host(self, name: str, site: Site) -> Host:
        """A new host on ``site``'s LAN (the next free address), its default route the
        site's gateway."""
        ns = self._netns(f"h{name}")
        ip = f"10.77.{site.index}.{len(site.hosts) + 2}"
        port = f"v{len(site.hosts)}"
        _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", port, "netns", site.ns)
        self.sh(site.ns, f"ip link set {port} master br0 up")
        self.sh(ns, f"ip addr add {ip}/24 dev eth0")
        self.sh(ns, "ip link set eth0 up")
        self.sh(ns, f"ip route add default via {site.gateway}")
        host = Host(name, ns, ip, site)
        site.hosts.append(host)
        self.hosts[name] = host
        return host

    def wan(self, a: Site, b: Site, *, delay_ms: float, loss: float, seed: int = 0) -> Relay:
        """Join two sites through a relay: ``delay_ms`` of round trip (half each way) and
        ``loss`` probability of dropping each packet, each direction."""
        dev = f"wan{len(self.relays)}"
        proc = self.spawn(
            None,
            f"relay-{a.name}-{b.name}",
            [
                sys.executable,
                str(ROLES),
                "relay",
                "--ns",
                a.ns,
                b.ns,
                "--dev",
                dev,
                "--delay-ms",
                str(delay_ms),
                "--loss",
                str(loss),
                "--seed",
                str(seed),
            ],
        )
        proc.expect("ready", timeout=30)
        for here, there in ((a, b), (b, a)):
            self.sh(here.ns, f"ip link set {dev} up")
            self.sh(here.ns, f"ip route add {there.subnet} dev {dev}")
        relay = Relay(a, b, proc, delay_ms, loss)
        self.relays.append(relay)
        return relay

    def spawn(
        self,
        host: Host | None,
        name: str,
        argv: Sequence[str],
        *,
        env: dict[str, str] | None = None,
    ) -> Proc:
        """Start ``argv`` in ``host``'s namespace (None: this one); killed by :meth:`close`."""
        if host is None:
            full = list(argv)
        else:  # the host's own /dev/shm (see the class docstring), then argv
            shm = self._shm / host.name
            shm.mkdir(parents=True, exist_ok=True)
            mount = 'mount --bind "$0" /dev/shm && exec "$@"'
            full = ["ip", "netns", "exec", host.ns, "sh", "-c", mount, str(shm), *argv]
        proc = Proc(name, full, env=env)
        self.procs.append(proc)
        return proc

    def python(self, host: Host, name: str, *args: str, **kw: Any) -> Proc:
        """``python netsim_roles.py ARGS`` (a role) in ``host``'s namespace."""
        return self.spawn(host, name, [sys.executable, str(ROLES), *args], **kw)

    def router(
        self,
        host: Host,
        *,
        connect: Iterable[Host] = (),
        port: int = ZENOH_PORT,
        config: Path | None = None,
        lease_ms: int | None = None,
    ) -> Proc:
        """A Zenoh router on ``host`` (``127.0.0.1`` and its LAN address), connected to the
        routers of ``connect``; returns once it listens. With ``config`` (a JSON5 file),
        that file's listen and connect endpoints instead. ``lease_ms``: its Zenoh lease
        (how soon it declares a silent neighbour gone; Zenoh's default is 10 s)."""
        if config is not None:
            args = ["router", "--config", str(config)]
        else:
            args = ["router", "--listen", f"tcp/127.0.0.1:{port}", host.endpoint(port)]
            args += [a for other in connect for a in ("--connect", other.endpoint(port))]
        if lease_ms is not None:
            args += ["--lease-ms", str(lease_ms)]
        proc = self.python(host, f"router-{host.name}", *args)
        proc.expect("ready", timeout=60)
        return proc

    def serve(
        self,
        host: Host,
        instance: str,
        cameras: dict[str, Path],
        *extra: str,
        zenoh_config: Path | None = None,
        timeout: float = 120.0,
    ) -> Proc:
        """``spherefast-service serve`` on ``host`` (CPU, no automatic mask), serving
        ``cameras`` (id -> calibration), in client mode on the host's router or with
        ``zenoh_config`` (``--zenoh-config``); returns once ready (``timeout`` 0: at
        once, the caller waits for its ``ready`` line, e.g. to start several at once)."""
        exe = shutil.which("spherefast-service", path=str(Path(sys.executable).parent))
        argv = [exe] if exe else [sys.executable, "-m", "spherefast_service.cli"]
        argv += ["--log-level", "WARNING", "serve"]
        if zenoh_config is not None:
            argv += ["--zenoh-config", str(zenoh_config)]
        else:
            argv += ["--mode", "client", "--connect", f"tcp/127.0.0.1:{ZENOH_PORT}"]
            argv += ["--multicast-scouting", "off"]
        argv += ["--instance", instance, "--device", "cpu", "--no-auto-mask", *extra]
        for cam, calib in cameras.items():
            argv += ["--camera", f"{cam}={calib}"]
        proc = self.spawn(host, f"serve-{instance}", argv)
        if timeout > 0:
            proc.expect("ready", timeout=timeout)
        return proc

    def close(self) -> None:
        """Kill every process (SIGKILL, group by group), then delete the namespaces."""
        if self._closed:
            return
        self._closed = True
        for proc in reversed(self.procs):
            proc.kill(signal.SIGKILL)
        for proc in self.procs:
            try:
                proc.proc.wait(10)
            except subprocess.TimeoutExpired:
                pass
        for ns in reversed(self._namespaces):
            _kill_namespace_pids(ns)  # anything a process left behind there
            _ip("netns", "del", ns, check=False)
        self._namespaces.clear()
        shutil.rmtree(self._shm, ignore_errors=True)

    # Measurements ---------------------------------------------------------------------

    def udp_ping(
        self, src: Host, dst: Host, *, count: int = 200, interval_s: float = 0.002, size: int = 64
    ) -> dict[str, Any]:
        """Round trips of ``count`` UDP datagrams from ``src`` to an echo on ``dst``, one
        every ``interval_s``: ``{"rtt_ms": [...], "lost": n, "sent": count}`` (lost: no
        echo within 0.5 s of the last datagram)."""
        echo = self.python(dst, f"echo-{dst.name}", "udp-echo", "--bind", f"{dst.ip}:9000")
        try:
            echo.expect("ready", timeout=30)
            ping = self.python(
                src,
                f"ping-{src.name}",
                "udp-ping",
                "--to",
                f"{dst.ip}:9000",
                "--count",
                str(count),
                "--interval",
                str(interval_s),
                "--size",
                str(size),
            )
            result = json.loads(ping.expect("result ", timeout=30 + 2 * count)[len("result ") :])
            ping.stop()
            return result
        finally:
            echo.stop()

    def tcp_round_trips(
        self, src: Host, dst: Host, *, request: int, reply: int, count: int = 50
    ) -> dict[str, Any]:
        """``count`` request/reply exchanges of ``request`` and ``reply`` bytes over one TCP
        connection (a detect query's shape without Zenoh): ``{"rtt_ms": [...]}``."""
        srv = self.python(dst, f"rr-{dst.name}", "tcp-reply", "--bind", f"{dst.ip}:9002")
        try:
            srv.expect("ready", timeout=30)
            cl = self.python(
                src,
                f"rr-{src.name}",
                "tcp-request",
                "--to",
                f"{dst.ip}:9002",
                "--request",
                str(request),
                "--reply",
                str(reply),
                "--count",
                str(count),
            )
            result = json.loads(cl.expect("result ", timeout=120)[len("result ") :])
            cl.stop()
            return result
        finally:
            srv.stop()

    def tcp_transfer(self, src: Host, dst: Host, *, nbytes: int) -> dict[str, Any]:
        """Send ``nbytes`` over one TCP connection from ``src`` to ``dst``: seconds from
        connect to the receiver's last byte, and the sender's retransmitted segments."""
        sink = self.python(dst, f"sink-{dst.name}", "tcp-sink", "--bind", f"{dst.ip}:9001")
        try:
            sink.expect("ready", timeout=30)
            send = self.python(
                src,
                f"send-{src.name}",
                "tcp-send",
                "--to",
                f"{dst.ip}:9001",
                "--bytes",
                str(nbytes),
            )
            sent = json.loads(send.expect("result ", timeout=120)[len("result ") :])
            got = json.loads(sink.expect("result ", timeout=30)[len("result ") :])
            send.stop()
            return {**sent, "received": got["received"]}
        finally:
            sink.stop()
