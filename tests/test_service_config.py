"""Service configuration: TOML, command-line overrides, validation, Zenoh pass-through."""

from __future__ import annotations

import json

import numpy as np
import pytest
from service_testing import SIZE_HW, write_calibrations

from service.cli import COMMANDS, config_from_args, main
from service.config import (
    CameraConfig,
    ConfigError,
    ZenohSettings,
    load_camera_model,
    load_config,
    load_mask,
)
from spherefast_warp import EquidistantModel, OCamModel
from spherefast_warp.errors import CalibrationError


@pytest.fixture
def calibs(tmp_path):
    return write_calibrations(tmp_path)


def write_toml(tmp_path, text: str):
    path = tmp_path / "service.toml"
    path.write_text(text)
    return path


def test_toml_with_precedence_flags_over_camera_over_detector(tmp_path, calibs):
    path = write_toml(
        tmp_path,
        """
device = "cpu"
record = "out.mcap"
stream_queue = 3
[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:7999"]
options = { "transport/shared_memory/enabled" = false }
[detector]
threshold = 30
n = 10
[[cameras]]
id = "front"
calibration = "front.txt"
threshold = 25
ring = "lens"
[[cameras]]
id = "rear"
calibration = "rear.json"
""",
    )
    cfg = load_config(path, overrides={"detector.n": 12, "zenoh.connect": ["tcp/10.0.0.1:7447"]})
    front, rear = cfg.cameras
    assert front == CameraConfig("front", calibs["front"], ring="lens", threshold=25, n=12)
    assert rear == CameraConfig("rear", calibs["rear"], threshold=30, n=12)
    assert (cfg.device, cfg.record, cfg.stream_queue) == ("cpu", tmp_path / "out.mcap", 3)
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7999",)
    assert cfg.zenoh.connect == ("tcp/10.0.0.1:7447",)
    assert cfg.zenoh.options == (("transport/shared_memory/enabled", False),)
    flagged = load_config(path, overrides={"detector.threshold": 40})
    assert [c.threshold for c in flagged.cameras] == [40, 40]


def test_camera_flags_add_or_replace_calibration(tmp_path, calibs):
    path = write_toml(tmp_path, '[[cameras]]\nid = "front"\ncalibration = "missing.txt"\n')
    cfg = load_config(
        path, cameras=[("front", str(calibs["front"])), ("side", str(calibs["rear"]))]
    )
    assert [(c.id, c.calibration) for c in cfg.cameras] == [
        ("front", calibs["front"]),
        ("side", calibs["rear"]),
    ]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "no camera configured"),
        ('colour = "red"\n', r"unknown key\(s\) \['colour'\]"),
        ('[[cameras]]\nid = "a/b"\ncalibration = "front.txt"\n', "must match"),
        (
            '[[cameras]]\nid = "a"\ncalibration = "front.txt"\nthreshold = "x"\n',
            "threshold must be int",
        ),
        (
            '[[cameras]]\nid = "a"\ncalibration = "front.txt"\nthreshold = true\n',
            "threshold must be int",
        ),
        ('[[cameras]]\nid = "a"\ncalibration = "nope.txt"\n', "does not exist"),
        ('[[cameras]]\nid = "a"\n', "no calibration file"),
        ('[[cameras]]\nid = "a"\ncalibration = "front.txt"\nfoo = 1\n', r"\['foo'\] in camera 'a'"),
        (
            '[[cameras]]\nid = "a"\ncalibration = "front.txt"\n[[cameras]]\nid = "a"\n'
            'calibration = "front.txt"\n',
            r"\['a'\] appear more than once",
        ),
        ('stream_queue = 0\n[[cameras]]\nid = "a"\ncalibration = "front.txt"\n', "at least 1"),
        (
            '[zenoh]\nmode = "satellite"\n[[cameras]]\nid = "a"\ncalibration = "front.txt"\n',
            "zenoh mode must be one of",
        ),
        (
            '[zenoh]\nconfig_file = "z.json5"\n[[cameras]]\nid = "a"\ncalibration = "front.txt"\n',
            "zenoh config file .* does not exist",
        ),
        ("this is = = not toml", "cannot read config"),
    ],
)
def test_invalid_configs(tmp_path, calibs, text, match):
    with pytest.raises(ConfigError, match=match):
        load_config(write_toml(tmp_path, text))


def test_zenoh_defaults_and_pass_through(tmp_path):
    default = ZenohSettings().to_zenoh(default_listen=["tcp/127.0.0.1:7447"])
    assert json.loads(default.get_json("mode")) == "peer"
    assert json.loads(default.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    client = ZenohSettings(mode="client").to_zenoh(default_listen=["tcp/127.0.0.1:7447"])
    assert json.loads(client.get_json("listen/endpoints")) != ["tcp/127.0.0.1:7447"]
    # A JSON5 file is used as it is: only explicitly given settings are layered on top.
    (tmp_path / "z.json5").write_text(
        '{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7001"] },'
        ' transport: { auth: { usrpwd: { user: "alice", password: "secret" } } } }'
    )
    conf = ZenohSettings(config_file=tmp_path / "z.json5", multicast_scouting=False).to_zenoh(
        default_listen=["tcp/127.0.0.1:7447"]
    )
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "alice"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_zenoh_rejects_bad_values():
    with pytest.raises(ConfigError, match="invalid Zenoh configuration"):
        ZenohSettings(options=(("scouting/multicast/enabled", "maybe"),)).to_zenoh()


def test_load_camera_models(calibs, tmp_path):
    ocam = load_camera_model(calibs["front"])
    assert isinstance(ocam, OCamModel) and ocam.size_hw == SIZE_HW
    equi = load_camera_model(calibs["rear"])
    assert isinstance(equi, EquidistantModel) and equi.size_hw == (256, 288)
    (tmp_path / "bad.json").write_text('{"type": "pinhole-of-doom", "size_hw": [4, 4]}')
    with pytest.raises(CalibrationError, match="type 'pinhole-of-doom'"):
        load_camera_model(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text('{"type": "equidistant", "size_hw": [4, 4], "f": 1}')
    with pytest.raises(CalibrationError, match="lack"):
        load_camera_model(tmp_path / "broken.json")


def test_load_mask(tmp_path):
    import cv2

    mask = np.zeros(SIZE_HW, np.uint8)
    mask[10:20, 30:40] = 255
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    np.testing.assert_array_equal(load_mask(tmp_path / "m.png", SIZE_HW), mask > 0)
    with pytest.raises(ConfigError, match="mask .* is 320x240, camera is 10x10"):
        load_mask(tmp_path / "m.png", (10, 10))
    with pytest.raises(ConfigError, match="cannot read mask"):
        load_mask(tmp_path / "none.png", SIZE_HW)


def test_serve_flags_map_onto_the_config(calibs):
    import argparse

    parser = argparse.ArgumentParser()
    COMMANDS["serve"][1](parser)
    args = parser.parse_args([
        "--camera", f"front={calibs['front']}", "--camera", f"rear={calibs['rear']}",
        "--listen", "tcp/127.0.0.1:7100", "--connect", "tcp/127.0.0.1:7200",
        "--device", "cpu", "--record", "x.mcap", "--record-frames", "--threshold", "33",
        "--multicast-scouting", "off", "--zenoh-option", "transport/auth/usrpwd/user=bob",
        "--request-queue", "4",
    ])  # fmt: skip
    cfg = config_from_args(args)
    assert [c.id for c in cfg.cameras] == ["front", "rear"]
    assert all(c.threshold == 33 for c in cfg.cameras)
    assert (cfg.zenoh.listen, cfg.zenoh.connect) == (
        ("tcp/127.0.0.1:7100",),
        ("tcp/127.0.0.1:7200",),
    )
    assert (cfg.device, cfg.record.name, cfg.record_frames, cfg.request_queue) == (
        "cpu",
        "x.mcap",
        True,
        4,
    )
    assert cfg.zenoh.multicast_scouting is False
    assert cfg.zenoh.options == (("transport/auth/usrpwd/user", "bob"),)


def test_serve_exits_2_on_a_bad_config(tmp_path, capsys):
    assert main(["serve", "--camera", f"a={tmp_path / 'missing.txt'}"]) == 2
    with pytest.raises(SystemExit):
        main(["serve", "--camera", "no-equals-sign"])
    assert "expected NAME=VALUE" in capsys.readouterr().err
