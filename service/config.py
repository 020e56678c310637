"""Service configuration: a TOML file, overridden by command-line flags, validated up front.

Example ``service.toml``::

    device = "cuda:0"            # omit: CUDA when present, else CPU
    cpu_fallback = true          # device unusable at start: run on the CPU (default: exit)
    record = "out.mcap"          # optional; record_frames = true adds the images
    foxglove_port = 8765         # optional: live view in the Foxglove app (docs/live-view.md)

    [zenoh]
    mode = "peer"                # peer | client | router
    listen = ["tcp/127.0.0.1:7447"]
    connect = []
    config_file = "zenoh.json5"  # optional, passed to Zenoh unchanged (TLS, auth, ACL)
    multicast_scouting = false
    options = { "transport/shared_memory/enabled" = true }   # any Zenoh key, JSON value

    [detector]                   # defaults for every camera: any detector option
    threshold = 20
    n = 9

    [[cameras]]
    id = "front"
    calibration = "front_calib.txt"   # any format spherefast_warp.camera.load reads
    ring = "lens"                     # any detector option, as in [detector]
    threshold = 25
    max_keypoints = 5000
    mask = "front_mask.png"           # non-zero where detection is allowed

The detector options are those of :class:`spherefast_warp.DetectorConfig` (the same
names, types, ranges and defaults as ``spherefast detect --help`` shows); each table goes
through :meth:`~spherefast_warp.DetectorConfig.from_mapping`. Relative paths are resolved
against the TOML file's folder (a ``--mask`` flag's against the working directory).
Precedence: command-line flags > the camera's table > ``[detector]`` > built-in defaults.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from spherefast_warp import DetectorConfig, ParameterError
from spherefast_warp.config import OPTIONS

from .keys import CAMERA_ID, camera_id_problem
from .live_view import FOXGLOVE_HOST
from .zenoh_config import DEFAULT_LISTEN, MODES, ConfigError, ZenohSettings

__all__ = [
    "DEFAULT_LISTEN",
    "CameraConfig",
    "ConfigError",
    "ServiceConfig",
    "ZenohSettings",
    "load_config",
]

#: Keys of a ``[[cameras]]`` table besides the detector options.
_CAMERA_KEYS = ("id", "calibration", "mask", "auto_mask", "ros_topic")
#: Keys of ``[detector]`` (and of the ``detector.*`` overrides): the options and a mask.
_DETECTOR_TABLE_KEYS = (*OPTIONS, "mask", "auto_mask")


@dataclass(frozen=True)
class CameraConfig:
    """One camera the service detects on.

    Attributes:
        id: the camera's name, a single Zenoh key chunk (``spherefast/v1/<id>/...``).
        calibration: a calibration file (:func:`spherefast_warp.camera.load` reads it).
        detector: the camera's detector options, every layer of the configuration applied.
        mask: optional image file, non-zero where detection is allowed.
        auto_mask: without a mask file, fit the camera's valid region to its frames
            (``SphereFast(mask="auto")``; default true).
        ros_topic: a ROS 2 image topic (``/front/image_raw``) to take frames from over
            rmw_zenoh; results go to ``<ros_topic>/keypoints`` and ``/annotations``.
    """

    id: str
    calibration: Path
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    mask: Path | None = None
    auto_mask: bool = True
    ros_topic: str | None = None


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``spherefast-service serve`` needs.

    Attributes:
        cameras: at least one camera, unique ids.
        device: Warp device for every detector (None: CUDA when present).
        zenoh: session settings (default: a peer listening on ``tcp/127.0.0.1:7447``).
        record, record_frames: MCAP output of every processed frame.
        stream_queue: frames kept per camera on the stream path (older ones are dropped).
        request_queue: queries in flight per camera before new ones get ``busy``.
        max_pixels: largest frame accepted (checked before decoding).
        max_frame_bytes: largest frame payload accepted, bytes (checked before the payload
            is copied or decoded; larger ones get ``too_large``); None: twice a camera's
            raw BGR frame plus 64 KiB. Zenoh's link limit
            (``transport/link/rx/max_message_size``) is set from it: twice the largest
            camera's, at least 4 MiB, unless the Zenoh configuration sets it.
        instance: name of this service instance (default: the Zenoh session id).
        cpu_fallback: if the device cannot be used at start (no GPU, a failing one), run
            on the CPU instead of exiting.
        foxglove_port, foxglove_host: the Foxglove live view's WebSocket server
            (:class:`~spherefast_service.live_view.LiveView`); None: no live view, 0: any
            free port.
    """

    cameras: tuple[CameraConfig, ...]
    device: str | None = None
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    record: Path | None = None
    record_frames: bool = False
    record_profile: str = "foxglove"
    ros_domain_id: int = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    ros_node_name: str = "spherefast"
    stream_queue: int = 2
    request_queue: int = 16
    max_pixels: int = 1 << 26
    max_frame_bytes: int | None = None
    instance: str | None = None
    cpu_fallback: bool = False
    foxglove_port: int | None = None
    foxglove_host: str = FOXGLOVE_HOST


def _typed(value: Any, kind: type | tuple[type, ...], where: str) -> Any:
    ok = isinstance(value, kind) and not (isinstance(value, bool) and kind in (int, float))
    if not ok:
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise ConfigError(f"{where} must be {names}, got {value!r}")
    return value


def _check_keys(table: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in {where}; allowed: {sorted(allowed)}")


def _path(value: Any, base: Path, where: str) -> Path:
    p = Path(_typed(value, (str, os.PathLike), where))
    return p if p.is_absolute() else base / p


def _endpoints(value: Any, where: str) -> tuple[str, ...]:
    items = [value] if isinstance(value, str) else _typed(value, (list, tuple), where)
    return tuple(_typed(v, str, f"{where}[]") for v in items)


def _detector(layers: Iterable[tuple[Mapping[str, Any], str]]) -> DetectorConfig:
    """The defaults with each ``(table, where)`` layer applied in turn (later ones win).

    Raises:
        ConfigError: a value of the wrong type or out of range (the message names its layer).
    """
    config = DetectorConfig()
    try:
        for table, where in layers:
            options = {k: v for k, v in table.items() if k in OPTIONS}
            config = DetectorConfig.from_mapping(options, base=config, where=where)
    except ParameterError as exc:
        raise ConfigError(str(exc)) from exc
    return config


def _camera(
    table: Mapping[str, Any], defaults: Mapping[str, Any], flags: Mapping[str, Any], base: Path
) -> CameraConfig:
    where = f"camera {table.get('id', '?')!r}"
    _check_keys(table, (*_CAMERA_KEYS, *OPTIONS), where)
    cam_id = _typed(table.get("id"), str, f"{where}: id")
    problem = camera_id_problem(cam_id)
    if problem is not None:
        raise ConfigError(f"camera id {cam_id!r} {problem}")
    if "calibration" not in table:
        raise ConfigError(f"{where} has no calibration file")
    detector = _detector(
        ((defaults, "[detector] "), (table, f"{where}: "), (flags, "command line: "))
    )
    mask = None
    for source, folder in ((flags, Path.cwd()), (table, base), (defaults, base)):
        if source.get("mask") is not None:
            mask = _path(source["mask"], folder, f"{where}: mask")
            break
    auto_mask = True
    for source in (flags, table, defaults):
        if source.get("auto_mask") is not None:
            auto_mask = _typed(source["auto_mask"], bool, f"{where}: auto_mask")
            break
    ros_topic = table.get("ros_topic")
    if ros_topic is not None:
        ros_topic = _typed(ros_topic, str, f"{where}: ros_topic")
        if not ros_topic.startswith("/") or "//" in ros_topic or ros_topic.endswith("/"):
            raise ConfigError(f"{where}: ros_topic must be a ROS 2 topic like /front/image_raw")
    return CameraConfig(
        id=cam_id,
        calibration=_path(table["calibration"], base, f"{where}: calibration"),
        detector=detector,
        mask=mask,
        auto_mask=auto_mask,
        ros_topic=ros_topic,
    )


def load_config(
    path: str | os.PathLike[str] | None = None,
    *,
    cameras: Iterable[tuple[str, str]] = (),
    overrides: Mapping[str, Any] | None = None,
    ros_topics: Iterable[tuple[str, str]] = (),
) -> ServiceConfig:
    """Read ``path`` (TOML), apply command-line values, validate.

    Args:
        path: the TOML file, or None for flags only.
        cameras: ``(id, calibration file)`` pairs from ``--camera``; an existing id gets
            the new calibration, a new id is added.
        overrides: flag values by dotted key (``"device"``, ``"zenoh.listen"``,
            ``"detector.threshold"``, ``"detector.mask"``, ...); None values are ignored.
            ``detector.*`` values beat every camera's table.
        ros_topics: ``(id, ROS 2 topic)`` pairs from ``--ros-topic``: beat the camera's
            ``ros_topic``.

    Raises:
        ConfigError: unreadable TOML, an unknown key, a wrong type or value, no camera,
            a duplicate camera id or a missing file.
    """
    data: dict[str, Any] = {}
    base = Path.cwd()
    if path is not None:
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot read config {path}: {exc}") from exc
        base = Path(path).resolve().parent
    top = {f.name for f in fields(ServiceConfig)} | {"detector"}
    _check_keys(data, top, str(path or "config"))
    zt = dict(_typed(data.get("zenoh", {}), dict, "[zenoh]"))
    dt = dict(_typed(data.get("detector", {}), dict, "[detector]"))
    _check_keys(zt, [f.name for f in fields(ZenohSettings)], "[zenoh]")
    _check_keys(dt, _DETECTOR_TABLE_KEYS, "[detector]")
    cams = [dict(_typed(c, dict, "[[cameras]]")) for c in data.get("cameras", [])]
    flags: dict[str, Any] = {}
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        section, _, name = key.rpartition(".")
        if section == "detector":
            flags[name] = value
            continue
        target = {"": data, "zenoh": zt}.get(section)
        if target is None:
            raise ConfigError(f"unknown override {key!r}")
        if name == "options" and isinstance(value, dict):
            value = {**_typed(target.get("options", {}), dict, "zenoh.options"), **value}
        target[name] = value
    _check_keys(flags, _DETECTOR_TABLE_KEYS, "the detector overrides")
    for cam_id, calib in cameras:
        found = [c for c in cams if c.get("id") == cam_id]
        if found:
            found[0]["calibration"] = calib
        else:
            cams.append({"id": cam_id, "calibration": str(Path(calib).resolve())})
    for cam_id, topic in ros_topics:
        found = [c for c in cams if c.get("id") == cam_id]
        if not found:
            raise ConfigError(f"--ros-topic {cam_id}={topic}: no camera {cam_id!r} is configured")
        found[0]["ros_topic"] = topic
    return _validate(data, zt, dt, flags, cams, base)


def _validate(
    data: dict[str, Any],
    zt: dict[str, Any],
    dt: dict[str, Any],
    flags: dict[str, Any],
    cams: list[dict[str, Any]],
    base: Path,
) -> ServiceConfig:
    cameras = tuple(_camera(c, dt, flags, base) for c in cams)
    if not cameras:
        raise ConfigError("no camera configured: add [[cameras]] or --camera NAME=CALIB_FILE")
    ids = [c.id for c in cameras]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise ConfigError(f"camera id(s) {dupes} appear more than once")
    for cam in cameras:
        for p in (cam.calibration, cam.mask):
            if p is not None and not p.is_file():
                raise ConfigError(f"camera {cam.id!r}: file {p} does not exist")
    mode = zt.get("mode")
    if mode is not None and mode not in MODES:
        raise ConfigError(f"zenoh mode must be one of {MODES}, got {mode!r}")
    options = _typed(zt.get("options", {}), dict, "zenoh.options")
    zenoh_settings = ZenohSettings(
        mode=mode,
        listen=None if zt.get("listen") is None else _endpoints(zt["listen"], "zenoh.listen"),
        connect=None if zt.get("connect") is None else _endpoints(zt["connect"], "zenoh.connect"),
        config_file=None
        if zt.get("config_file") is None
        else _path(zt["config_file"], base, "zenoh.config_file"),
        multicast_scouting=None
        if zt.get("multicast_scouting") is None
        else _typed(zt["multicast_scouting"], bool, "zenoh.multicast_scouting"),
        options=tuple((str(k), v) for k, v in options.items()),
    )
    if zenoh_settings.config_file is not None and not zenoh_settings.config_file.is_file():
        raise ConfigError(f"zenoh config file {zenoh_settings.config_file} does not exist")
    cfg = ServiceConfig(cameras=cameras, zenoh=zenoh_settings)
    updates: dict[str, Any] = {}
    if data.get("device") is not None:
        updates["device"] = _typed(data["device"], str, "device")
    if data.get("record") is not None:
        updates["record"] = _path(data["record"], base, "record")
    if data.get("record_frames") is not None:
        updates["record_frames"] = _typed(data["record_frames"], bool, "record_frames")
    if data.get("cpu_fallback") is not None:
        updates["cpu_fallback"] = _typed(data["cpu_fallback"], bool, "cpu_fallback")
    if data.get("instance") is not None:
        inst = _typed(data["instance"], str, "instance")
        if not CAMERA_ID.match(inst):
            raise ConfigError(f"instance {inst!r} must match {CAMERA_ID.pattern}")
        updates["instance"] = inst
    if data.get("record_profile") is not None:
        profile = _typed(data["record_profile"], str, "record_profile")
        if profile not in ("foxglove", "ros2"):
            raise ConfigError(f"record_profile must be foxglove or ros2, got {profile!r}")
        updates["record_profile"] = profile
    if data.get("ros_domain_id") is not None:
        domain = _typed(data["ros_domain_id"], int, "ros_domain_id")
        if not 0 <= domain <= 232:
            raise ConfigError(f"ros_domain_id must be in 0..232 (ROS 2's range), got {domain}")
        updates["ros_domain_id"] = domain
    if data.get("foxglove_port") is not None:
        port = _typed(data["foxglove_port"], int, "foxglove_port")
        if not 0 <= port <= 65535:
            raise ConfigError(f"foxglove_port must be in 0..65535 (0: any free one), got {port}")
        updates["foxglove_port"] = port
    if data.get("foxglove_host") is not None:
        updates["foxglove_host"] = _typed(data["foxglove_host"], str, "foxglove_host")
    if data.get("ros_node_name") is not None:
        updates["ros_node_name"] = _typed(data["ros_node_name"], str, "ros_node_name")
    for key in ("stream_queue", "request_queue", "max_pixels", "max_frame_bytes"):
        if data.get(key) is not None:
            value = _typed(data[key], int, key)
            if value < 1:
                raise ConfigError(f"{key} must be at least 1, got {value}")
            updates[key] = value
    return replace(cfg, **updates)
