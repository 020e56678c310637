"""Loopback deployment helpers: free ports, endpoints and a router-mode session.

Used by the tests, the load test and the scale-out benchmark, which all run Zenoh peers on
explicit 127.0.0.1 endpoints with multicast scouting off.
"""

from __future__ import annotations

import json
import socket

import zenoh


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    """The Zenoh TCP endpoint of ``port`` on 127.0.0.1."""
    return f"tcp/127.0.0.1:{port}"


def router_session(port: int) -> zenoh.Session:
    """A router-mode Zenoh session listening on loopback (zenohd is not needed)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint(port)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)
