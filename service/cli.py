"""``spherefast-service``: the command line of the detection service.

Subcommands live in :data:`COMMANDS` (a :class:`~spherefast_warp.subcommands.Subcommand`
table, the same pattern as ``spherefast``'s): adding one is a line here and two small
functions in its own module; only the chosen command's module is imported.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from spherefast_warp import DetectorConfig, __version__
from spherefast_warp.subcommands import Subcommand, parse_args, run

from .live_view import add_foxglove_arguments
from .zenoh_config import MODES

log = logging.getLogger("spherefast.service")


def _key_value(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return name, value


def _json5_value(text: str) -> tuple[str, Any]:
    import json

    name, value = _key_value(text)
    try:
        return name, json.loads(value)
    except ValueError:
        return name, value  # a bare string


def _on_off(text: str) -> bool:
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError("expected on or off")
    return text == "on"


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``serve``: every config-file field, and the minimum scripts rely on."""
    p.add_argument("--config", metavar="FILE", help="service TOML file")
    p.add_argument(
        "--camera",
        metavar="NAME=CALIB_FILE",
        type=_key_value,
        action="append",
        default=[],
        help="serve a camera (repeatable)",
    )
    z = p.add_argument_group("zenoh")
    z.add_argument("--mode", choices=MODES)
    z.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        help="listen endpoint (repeatable; default tcp/127.0.0.1:7447)",
    )
    z.add_argument("--connect", metavar="ENDPOINT", action="append", help="repeatable")
    z.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config, used unchanged")
    z.add_argument(
        "--zenoh-option",
        metavar="KEY=JSON",
        type=_json5_value,
        action="append",
        default=[],
        help="set any Zenoh config key, e.g. transport/auth/usrpwd/user",
    )
    z.add_argument("--multicast-scouting", type=_on_off, metavar="on|off")
    d = p.add_argument_group("device")
    d.add_argument("--device", help="Warp device, e.g. cpu or cuda:0 (default: CUDA if any)")
    d.add_argument(
        "--cpu-fallback",
        action="store_true",
        default=None,
        help="run on the CPU if the device cannot be used at start (default: exit)",
    )
    DetectorConfig.add_arguments(
        p, title="detector (every camera; beats the config file's [detector] and cameras)"
    )
    p.add_argument("--mask", metavar="FILE", help="detection mask image for every camera")
    p.add_argument(
        "--auto-mask",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="without a mask file, fit each camera's valid region (image circle, blind "
        "spot) to its frames [default: on]",
    )
    s = p.add_argument_group("service")
    s.add_argument("--record", metavar="FILE", help="write keypoints to this MCAP file")
    s.add_argument(
        "--record-frames", action="store_true", default=None, help="also record the frames"
    )
    s.add_argument("--stream-queue", type=int, help="newest stream frames kept per camera")
    s.add_argument("--request-queue", type=int, help="waiting requests per camera before busy")
    s.add_argument("--max-pixels", type=int)
    s.add_argument("--instance", help="name of this instance (default: Zenoh session id)")
    s.add_argument(
        "--record-profile",
        choices=("foxglove", "ros2"),
        help="MCAP channels of --record: Foxglove protobuf or a ROS 2 bag [default: foxglove]",
    )
    add_foxglove_arguments(s)
    r = p.add_argument_group("ROS 2 over rmw_zenoh (docs/wire-format.md)")
    r.add_argument(
        "--ros-topic",
        metavar="NAME=TOPIC",
        type=_key_value,
        action="append",
        default=[],
        help="take camera NAME's frames from a ROS 2 image topic "
        "(repeatable); results go to TOPIC/keypoints and TOPIC/annotations",
    )
    r.add_argument("--ros-domain-id", type=int, help="ROS_DOMAIN_ID [default: $ROS_DOMAIN_ID or 0]")


def config_from_args(args: argparse.Namespace) -> Any:
    """The validated :class:`~spherefast_service.config.ServiceConfig` for ``serve``'s flags.

    Raises:
        ConfigError: invalid file or flags.
    """
    from .config import load_config

    overrides = {
        "device": args.device,
        "cpu_fallback": args.cpu_fallback,
        "record": args.record,
        "record_frames": args.record_frames,
        "stream_queue": args.stream_queue,
        "request_queue": args.request_queue,
        "max_pixels": args.max_pixels,
        "instance": args.instance,
        "record_profile": args.record_profile,
        "foxglove_port": args.foxglove,
        "foxglove_host": args.foxglove_host,
        "ros_domain_id": args.ros_domain_id,
        "zenoh.mode": args.mode,
        "zenoh.listen": args.listen,
        "zenoh.connect": args.connect,
        "zenoh.config_file": args.zenoh_config,
        "zenoh.multicast_scouting": args.multicast_scouting,
        "zenoh.options": dict(args.zenoh_option) or None,
    }
    given = {**DetectorConfig.args_given(args), "mask": args.mask, "auto_mask": args.auto_mask}
    overrides.update({f"detector.{name}": value for name, value in given.items()})
    return load_config(
        args.config, cameras=args.camera, overrides=overrides, ros_topics=args.ros_topic
    )


def run_serve(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM; the recording is finalised on the way out."""
    from spherefast_warp.errors import DeviceError

    from .config import ConfigError
    from .node import DetectionService

    try:
        config = config_from_args(args)
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with DetectionService(config):
            print("ready", flush=True)  # scripts wait for this line
            while not stop.wait(1.0):
                pass
    except DeviceError as exc:
        log.error("cannot start on the requested device: %s", exc)
        return 1
    except Exception as exc:
        log.error("service failed: %s: %s", type(exc).__name__, exc)
        return 1
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


#: Every sub-command: name -> where it lives (imported only when chosen).
COMMANDS: dict[str, Subcommand] = {
    "serve": Subcommand("run the detection service", __name__, "add_serve_arguments", "run_serve"),
    "bench": Subcommand(
        "latency and throughput against in-process detect", "spherefast_service.bench"
    ),
    "process": Subcommand(
        "detect corners in an MCAP recording",
        "spherefast_service.process",
        "add_process_arguments",
        "process_main",
    ),
    "replay": Subcommand(
        "publish an MCAP recording's frames to the service",
        "spherefast_service.replay",
        "add_replay_arguments",
        "replay_main",
    ),
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``spherefast-service``."""
    parser = argparse.ArgumentParser(prog="spherefast-service", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument(
        "--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR [default: INFO]"
    )
    args = parse_args(parser, COMMANDS, argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    return run(COMMANDS, args)


if __name__ == "__main__":
    sys.exit(main())
