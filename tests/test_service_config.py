"""Service configuration: TOML, command-line overrides, validation, Zenoh pass-through."""

from __future__ import annotations

import json

import pytest
from service_testing import write_calibrations

from spherefast_service.cli import add_serve_arguments, config_from_args, main
from spherefast_service.config import CameraConfig, ConfigError, ZenohSettings, load_config
from spherefast_warp import DetectorConfig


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
    assert front == CameraConfig(
        "front", calibs["front"], DetectorConfig(ring="lens", threshold=25, n=12)
    )
    assert rear == CameraConfig("rear", calibs["rear"], DetectorConfig(threshold=30, n=12))
    assert (cfg.device, cfg.record, cfg.stream_queue) == ("cpu", tmp_path / "out.mcap", 3)
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7999",)
    assert cfg.zenoh.connect == ("tcp/10.0.0.1:7447",)
    assert cfg.zenoh.options == (("transport/shared_memory/enabled", False),)
    flagged = load_config(path, overrides={"detector.threshold": 40})
    assert [c.detector.threshold for c in flagged.cameras] == [40, 40]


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
        ('[[cameras]]\nid = "a/b"\ncalibration = "front.txt"\n', "contains '/'"),
        (
            '[[cameras]]\nid = "a"\ncalibration = "front.txt"\nthreshold = "x"\n',
            "camera 'a': threshold must be an integer, got 'x'",
        ),
        (
            '[[cameras]]\nid = "a"\ncalibration = "front.txt"\nthreshold = true\n',
            "camera 'a': threshold must be an integer, got True",
        ),
        (
            '[detector]\nn = 17\n[[cameras]]\nid = "a"\ncalibration = "front.txt"\n',
            r"\[detector\] n must be in 9..16, got 17",
        ),
        (
            '[detector]\nnms = true\n[[cameras]]\nid = "a"\ncalibration = "front.txt"\n',
            r"unknown key\(s\) \['nms'\] in \[detector\]",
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


def test_zenoh_defaults_yield_to_what_the_user_sets(tmp_path):
    """The service's link limit (issue 17 item 7) applies unless the file or an option
    sets that key."""
    key, ours = "transport/link/rx/max_message_size", {"transport/link/rx/max_message_size": 5}
    assert json.loads(ZenohSettings().to_zenoh(defaults=ours).get_json(key)) == 5
    opt = ZenohSettings(options=((key, 7),)).to_zenoh(defaults=ours)
    assert json.loads(opt.get_json(key)) == 7
    (tmp_path / "z.json5").write_text("{ transport: { link: { rx: { max_message_size: 9 } } } }")
    from_file = ZenohSettings(config_file=tmp_path / "z.json5").to_zenoh(defaults=ours)
    assert json.loads(from_file.get_json(key)) == 9


def test_max_frame_bytes(tmp_path, calibs):
    text = f'max_frame_bytes = 1000\n[[cameras]]\nid = "front"\ncalibration = "{calibs["front"]}"\n'
    assert load_config(write_toml(tmp_path, text)).max_frame_bytes == 1000
    with pytest.raises(ConfigError, match="max_frame_bytes must be at least 1"):
        load_config(write_toml(tmp_path, text.replace("1000", "0")))


def test_zenoh_rejects_bad_values():
    with pytest.raises(ConfigError, match="invalid Zenoh configuration"):
        ZenohSettings(options=(("scouting/multicast/enabled", "maybe"),)).to_zenoh()


def test_serve_flags_map_onto_the_config(calibs):
    import argparse

    parser = argparse.ArgumentParser()
    add_serve_arguments(parser)
    args = parser.parse_args(
        [
            "--camera",
            f"front={calibs['front']}",
            "--camera",
            f"rear={calibs['rear']}",
            "--listen",
            "tcp/127.0.0.1:7100",
            "--connect",
            "tcp/127.0.0.1:7200",
            "--device",
            "cpu",
            "--record",
            "x.mcap",
            "--record-frames",
            "--threshold",
            "33",
            "--multicast-scouting",
            "off",
            "--zenoh-option",
            "transport/auth/usrpwd/user=bob",
            "--request-queue",
            "4",
        ]
    )
    cfg = config_from_args(args)
    assert [c.id for c in cfg.cameras] == ["front", "rear"]
    assert all(c.detector.threshold == 33 for c in cfg.cameras)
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


def test_every_detector_option_goes_through_detector_config(tmp_path, calibs):
    path = write_toml(
        tmp_path,
        """
[detector]
nonmax = false
apex_shift = 0.5
layout = "affine"
[[cameras]]
id = "front"
calibration = "front.txt"
merge = 0.0
max_keypoints = 700
k = 0.25
ring = "linear"
""",
    )
    (cam,) = load_config(path).cameras
    assert cam.detector == DetectorConfig(
        nonmax=False,
        apex_shift=0.5,
        layout="affine",
        merge=0.0,
        max_keypoints=700,
        k=0.25,
        ring="linear",
    )
    # the same keys, names and ranges as DetectorConfig.from_mapping
    assert cam.detector == DetectorConfig.from_mapping(
        {
            "nonmax": False,
            "apex_shift": 0.5,
            "layout": "affine",
            "merge": 0.0,
            "max_keypoints": 700,
            "k": 0.25,
            "ring": "linear",
        }
    )


def test_flags_of_every_detector_option_beat_the_file(tmp_path, calibs):
    import argparse

    path = write_toml(
        tmp_path,
        '[[cameras]]\nid = "front"\ncalibration = "front.txt"\nnonmax = true\nmerge = 1.0\n',
    )
    parser = argparse.ArgumentParser()
    add_serve_arguments(parser)
    args = parser.parse_args(
        [
            "--config",
            str(path),
            "--no-nonmax",
            "--merge",
            "0.5",
            "--layout",
            "exact",
            "--max-keypoints",
            "9",
        ]
    )
    (cam,) = config_from_args(args).cameras
    assert cam.detector == DetectorConfig(nonmax=False, merge=0.5, layout="exact", max_keypoints=9)
    with pytest.raises(SystemExit):  # the flag's own validation, from the option table
        parser.parse_args(["--threshold", "0"])


def test_mask_precedence_flag_over_camera_over_detector(tmp_path, calibs):
    for name in ("d.png", "c.png", "f.png"):
        (tmp_path / name).write_bytes(b"")
    path = write_toml(
        tmp_path,
        '[detector]\nmask = "d.png"\n'
        '[[cameras]]\nid = "front"\ncalibration = "front.txt"\n'
        'mask = "c.png"\n[[cameras]]\nid = "rear"\n'
        'calibration = "rear.json"\n',
    )
    front, rear = load_config(path).cameras
    assert (front.mask, rear.mask) == (tmp_path / "c.png", tmp_path / "d.png")
    flagged = load_config(path, overrides={"detector.mask": str(tmp_path / "f.png")})
    assert {c.mask for c in flagged.cameras} == {tmp_path / "f.png"}
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['colour'\] in the detector"):
        load_config(path, overrides={"detector.colour": "red"})
