"""The ``process`` command: round trips, outputs read back with mcap's reader, bad input."""

from __future__ import annotations

import dataclasses
import hashlib
import io
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from test_mcap_fixtures import (
    KINDS,
    PERIOD,
    SIZE_HW,
    T0,
    frames,
    small_model,
    write_calib,
    write_foxglove_json,
    write_kind,
    write_ros2,
)

from spherefast_service.cli import main
from spherefast_service.codec.messages import decode_keypoints_cdr, decode_keypoints_proto
from spherefast_service.process import (
    EXIT_DAMAGED,
    EXIT_INTERRUPTED,
    EXIT_NOTHING,
    EXIT_OK,
    EXIT_USAGE,
    ProcessError,
    ProcessOptions,
    parse_calib,
    run_process,
)
from spherefast_service.progress import Progress
from spherefast_warp import DetectorConfig, EquidistantModel, SphereFast

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def calib(tmp_path: Path) -> Path:
    return write_calib(tmp_path / "calib_results.txt")


def _read_output(path: Path) -> tuple[dict[str, list], dict[str, list[dict]]]:
    """Messages by topic ``(log_time, data)`` and metadata by name, via the seeking reader."""
    by_topic: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _, channel, msg in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append((msg.log_time, msg.data))
        _KIND.update(
            {
                ch.topic: reader.get_summary().schemas[ch.schema_id].name
                for ch in reader.get_summary().channels.values()
            }
        )
        meta: dict[str, list[dict]] = {}
        for m in reader.iter_metadata():
            meta.setdefault(m.name, []).append(dict(m.metadata))
    return by_topic, meta


_KIND: dict[str, str] = {}  # topic -> schema name of the last output read


def _keypoints(topic: str, data: bytes):
    """Decode a keypoints message of either profile (by its channel's schema)."""
    cdr = _KIND[topic] == "spherefast_msgs/msg/Keypoints"
    return decode_keypoints_cdr(data) if cdr else decode_keypoints_proto(data)


def _annotation_points(topic: str, data: bytes):
    """(points [N, 2], stamp_ns) of an annotations message of either profile."""
    if _KIND[topic] == "foxglove.ImageAnnotations":
        ann = ImageAnnotations.FromString(data).points[0]
        return np.array([(p.x, p.y) for p in ann.points]), ann.timestamp.ToNanoseconds()
    from mcap.records import Schema

    from spherefast_service.msgs import ANNOTATIONS_TYPE, ros2msg_schema

    schema = Schema(
        id=1,
        name=ANNOTATIONS_TYPE,
        encoding="ros2msg",
        data=ros2msg_schema(ANNOTATIONS_TYPE).encode(),
    )
    ann = Ros2DecoderFactory().decoder_for("cdr", schema)(data).points[0]
    stamp = ann.timestamp.sec * 10**9 + ann.timestamp.nanosec
    return np.array([(p.x, p.y) for p in ann.points]), stamp


def _opts(src: Path, out: Path, calib_path: Path, **kw) -> ProcessOptions:
    return ProcessOptions(
        input=str(src), output=str(out), calib={None: str(calib_path)}, device="cpu", **kw
    )


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip_matches_in_process_detect(tmp_path: Path, calib: Path, kind: str) -> None:
    imgs = frames(3)
    src = write_kind(kind, tmp_path / "in.mcap", imgs)
    out = tmp_path / "out.mcap"
    summary = run_process(_opts(src, out, calib), log=None)
    assert summary.exit_code == EXIT_OK and summary.frames == 3
    topic = "/cam/image_raw" if kind.startswith("ros2") else "/cam/image"
    msgs, meta = _read_output(out)
    assert sorted(msgs) == [f"{topic}/annotations", f"{topic}/keypoints"]
    assert [t for t, _ in msgs[f"{topic}/keypoints"]] == [T0 + i * PERIOD for i in range(3)]
    det = SphereFast(small_model(), device="cpu")
    for i, ((_, kp_data), (_, ann_data)) in enumerate(
        zip(msgs[f"{topic}/keypoints"], msgs[f"{topic}/annotations"], strict=True)
    ):
        ref = det.detect(imgs[i])
        got = _keypoints(f"{topic}/keypoints", kp_data)
        assert len(ref) > 0
        np.testing.assert_array_equal(got.xy, ref.xy)
        np.testing.assert_array_equal(got.bearings, ref.bearings)
        np.testing.assert_array_equal(got.scores, ref.scores)
        assert (got.sequence, got.stamp_ns, got.frame_id) == (i, T0 + i * PERIOD + 7, "cam")
        pts, stamp = _annotation_points(f"{topic}/annotations", ann_data)
        np.testing.assert_allclose(pts, ref.xy + 0.5, atol=1e-5)  # Foxglove: corner origin
        assert stamp == T0 + i * PERIOD + 7
    ros2 = kind.startswith("ros2")
    assert _KIND[f"{topic}/keypoints"] == (
        "spherefast_msgs/msg/Keypoints" if ros2 else "spherefast.v1.Keypoints"
    )
    assert meta["spherefast.detector"][0]["threshold"] == "20"
    assert meta["spherefast.calibration"][0]["calib_results.txt"] == calib.read_text()
    assert not (tmp_path / "out.mcap.partial").exists()


def test_copy_input_keeps_input_channels_byte_for_byte(tmp_path: Path, calib: Path) -> None:
    src = write_ros2(tmp_path / "in.mcap", frames(2))
    out = tmp_path / "out.mcap"
    run_process(_opts(src, out, calib, copy_input=True), log=None)
    got, _ = _read_output(out)
    ref, _ = _read_output(src)
    assert got["/cam/image_raw"] == ref["/cam/image_raw"]
    assert len(got["/cam/image_raw/keypoints"]) == 2


def test_bad_frames_are_counted_not_fatal(tmp_path: Path, calib: Path) -> None:
    big = np.zeros((SIZE_HW[0] + 2, SIZE_HW[1]), np.uint8)
    src = write_foxglove_json(
        tmp_path / "in.mcap",
        [frames(1)[0], big],
        extra=[
            b'{"width": 2, "height": 1, "encoding": "nv21", "data": "AAAA"}',
            b"{broken json",
        ],
    )
    summary = run_process(_opts(src, tmp_path / "o.mcap", calib), log=None)
    assert summary.frames == 1
    assert dict(summary.skipped) == {"size-mismatch": 1, "unknown-encoding": 1, "bad-message": 1}
    assert summary.exit_code == EXIT_OK
    assert "skipped 3 messages (bad-message: 1, size-mismatch: 1, unknown-encoding: 1)" in (
        summary.lines()
    )


def test_undecodable_png_and_nothing_processed(tmp_path: Path, calib: Path) -> None:
    src = write_foxglove_json(
        tmp_path / "in.mcap",
        [],
        compressed=True,
        extra=[b'{"format": "png", "data": "iVBORw0KGgo="}'],
    )
    summary = run_process(_opts(src, tmp_path / "o.mcap", calib), log=None)
    assert dict(summary.skipped) == {"undecodable": 1}
    assert summary.exit_code == EXIT_NOTHING


@pytest.mark.parametrize("damage", ["truncate", "corrupt"])
def test_damaged_input_gives_valid_output_and_nonzero_exit(
    tmp_path: Path, calib: Path, damage: str
) -> None:
    src = write_ros2(tmp_path / "in.mcap", frames(6), chunk_size=1024)
    data = bytearray(src.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    digest = hashlib.sha256(bad.read_bytes()).hexdigest()
    out = tmp_path / "out.mcap"
    log = io.StringIO()
    summary = run_process(_opts(bad, out, calib), log=log)
    assert summary.exit_code == EXIT_DAMAGED
    assert 0 < summary.frames < 6
    msgs, meta = _read_output(out)  # the seeking reader: a finished, indexed file
    assert len(msgs["/cam/image_raw/keypoints"]) == summary.frames
    run = meta["spherefast.run"][0]
    assert (run["input_complete"], run["damaged_chunks"]) == (
        ("false", "0") if damage == "truncate" else ("true", "1")
    )
    assert "messages recovered" in log.getvalue()
    assert hashlib.sha256(bad.read_bytes()).hexdigest() == digest


def test_interrupt_finalises_the_output(tmp_path: Path, calib: Path) -> None:
    src = write_ros2(tmp_path / "in.mcap", frames(6))
    det = SphereFast(small_model(), device="cpu")
    calls = []

    class Interrupting:
        model = det.model
        lut = det.lut
        settings = det.settings

        def detect(self, image: np.ndarray, mask: np.ndarray | None = None):
            calls.append(1)
            if len(calls) == 4:
                raise KeyboardInterrupt  # what Ctrl-C raises in the main thread
            return det.detect(image, mask=mask)

    out = tmp_path / "out.mcap"
    summary = run_process(
        _opts(src, out, calib), log=None, detector_factory=lambda topic: Interrupting()
    )
    assert summary.exit_code == EXIT_INTERRUPTED and summary.interrupted
    msgs, meta = _read_output(out)
    assert len(msgs["/cam/image_raw/keypoints"]) == 3
    assert meta["spherefast.run"][0]["interrupted"] == "true"


def test_calibration_per_topic(tmp_path: Path) -> None:
    a = write_ros2(tmp_path / "a.mcap", frames(2), topic="/left/image_raw")
    cal = write_calib(tmp_path / "left.txt")
    opts = ProcessOptions(
        input=str(a),
        output=str(tmp_path / "o.mcap"),
        device="cpu",
        calib={"/right/image_raw": str(cal)},
    )
    summary = run_process(opts, log=None)
    assert dict(summary.skipped) == {"no-calibration": 2}
    opts.calib = {"/left/image_raw": str(cal)}
    assert run_process(opts, log=None).per_topic == {"/left/image_raw": 2}


def test_parse_calib(tmp_path: Path) -> None:
    f = write_calib(tmp_path / "c.txt")
    assert parse_calib([str(f), "/x=y.txt"]) == {None: str(f), "/x": "y.txt"}
    with pytest.raises(ProcessError, match="given twice for /x"):
        parse_calib(["/x=a", "/x=b"])


def _cli(*argv: str) -> int:
    return main(["process", *argv])


def test_cli_errors_and_quiet(tmp_path: Path, calib: Path, capsys) -> None:
    src = write_ros2(tmp_path / "in.mcap", frames(2))
    out = tmp_path / "out.mcap"
    assert (
        _cli(
            str(src),
            "-o",
            str(out),
            "--calib",
            str(calib),
            "--quiet",
            "--device",
            "cpu",
            "--overlay",
            str(tmp_path / "o.png"),
        )
        == EXIT_OK
    )
    assert capsys.readouterr().err == "" and (tmp_path / "o.png").stat().st_size > 0
    cases = [
        ((str(src), "-o", str(src), "--calib", str(calib)), "is the input"),
        ((str(calib), "-o", str(out), "--calib", str(calib)), "is not an MCAP file"),
        ((str(src), "-o", str(out), "--calib", str(tmp_path / "no.txt")), "cannot read"),
        (
            (str(src), "-o", str(out), "--calib", str(calib), "--topic", "/nope"),
            "topic(s) /nope not in",
        ),
        (
            (str(src), "-o", str(tmp_path / "no" / "o.mcap"), "--calib", str(calib)),
            "does not exist",
        ),
    ]
    for argv, message in cases:
        assert _cli(*argv, "--device", "cpu", "--force") == EXIT_USAGE
        assert message in capsys.readouterr().err
    # an existing output is replaced only when asked
    assert _cli(str(src), "-o", str(out), "--calib", str(calib), "--device", "cpu") == EXIT_USAGE
    assert "exists; --force replaces it" in capsys.readouterr().err


def test_nothing_to_detect_leaves_no_output_and_sizes_are_stated(tmp_path: Path, calib: Path):
    """Exit 3 (every message skipped) leaves no empty file; a size mismatch names both."""
    src = write_ros2(tmp_path / "in.mcap", frames(2))
    other = tmp_path / "other.json"
    other.write_text(
        __import__("json").dumps(EquidistantModel.from_fov(190.0, size_hw=(50, 70)).params())
    )
    out = tmp_path / "out.mcap"
    opts = ProcessOptions(input=str(src), output=str(out), device="cpu", calib={None: str(other)})
    summary = run_process(opts, log=None)
    assert summary.exit_code == EXIT_NOTHING and summary.frames == 0
    assert not out.exists()
    text = "\n".join(summary.lines())
    assert f"frames {SIZE_HW[1]}x{SIZE_HW[0]}, calibration 70x50" in text
    assert "no output written" in text


def test_the_summary_reports_start_up_and_steady_rate(tmp_path: Path, calib: Path) -> None:
    src = write_ros2(tmp_path / "in.mcap", frames(4))
    opts = ProcessOptions(
        input=str(src), output=str(tmp_path / "o.mcap"), device="cpu", calib={None: str(calib)}
    )
    summary = run_process(opts, log=None)
    assert summary.frames == 4
    assert 0 < summary.startup_s <= summary.elapsed_s
    assert summary.steady_fps > 0
    assert "start-up" in summary.lines()[0] and "fps" in summary.lines()[0]


def test_cli_detector_flags_reach_the_detector_and_the_metadata(
    tmp_path: Path, calib: Path
) -> None:
    imgs = frames(2)
    src = write_ros2(tmp_path / "in.mcap", imgs)
    out = tmp_path / "out.mcap"
    flags = ["--threshold", "35", "--no-nonmax", "--max-keypoints", "40", "--ring", "planar"]
    assert (
        _cli(str(src), "-o", str(out), "--calib", str(calib), "--quiet", "--device", "cpu", *flags)
        == EXIT_OK
    )
    config = DetectorConfig(threshold=35, nonmax=False, max_keypoints=40, ring="planar")
    det = SphereFast(small_model(), config, device="cpu")
    msgs, meta = _read_output(out)
    for (_, data), img in zip(msgs["/cam/image_raw/keypoints"], imgs, strict=True):
        got, ref = _keypoints("/cam/image_raw/keypoints", data), det.detect(img)
        np.testing.assert_array_equal(got.xy, ref.xy)
        assert got.settings == det.settings
    written = meta["spherefast.detector"][0]
    assert {k: written[k] for k in ("threshold", "nonmax", "max_keypoints", "ring")} == {
        "threshold": "35",
        "nonmax": "false",
        "max_keypoints": "40",
        "ring": "planar",
    }


def test_progress_bar_on_a_terminal() -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    bar = Progress(10, out, enabled=True)
    bar.update(5, force=True)
    bar.close(10)
    text = out.getvalue()
    assert "5/10 frames" in text and "ETA" in text and "10/10 frames" in text
    assert text.endswith("\n")
    silent = io.StringIO()
    Progress(10, silent, enabled=False).update(3, force=True)
    assert silent.getvalue() == ""


@pytest.mark.parametrize("name", ["fisheye_foxglove", "fisheye_ros2"])
def test_bundled_recordings(tmp_path: Path, name: str) -> None:
    rec = REPO / "recordings" / f"{name}.mcap"
    if not rec.exists():
        pytest.skip("recordings/ not generated (tools/make_recordings.py)")
    out = tmp_path / "out.mcap"
    opts = ProcessOptions(
        input=str(rec),
        output=str(out),
        device="cpu",
        calib={None: str(REPO / "recordings" / f"{name}_calib.txt")},
    )
    summary = run_process(opts, log=None)
    assert summary.exit_code == EXIT_OK and summary.frames in (30, 60)
    # the automatic valid region (on by default) finds what the bundled mask file says:
    # within 5% of its keypoints (without either, the black border adds ~8x more)
    bundled = run_process(
        dataclasses.replace(
            opts,
            output=str(tmp_path / "bundled.mcap"),
            mask=str(REPO / "recordings" / f"{name}_mask.png"),
        ),
        log=None,
    )
    assert summary.keypoints / summary.frames > 20
    assert abs(summary.keypoints - bundled.keypoints) <= 0.05 * bundled.keypoints


def test_without_a_mask_each_topic_gets_its_valid_region_recorded(tmp_path):
    """Issue 16: the automatic valid region is on by default, per topic, and recorded."""
    from mcap.reader import make_reader

    from spherefast_service.process import ProcessOptions, run_process

    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "out.mcap"
    opts = ProcessOptions(
        input=str(repo / "recordings" / "fisheye_ros2.mcap"),
        output=str(out),
        calib={None: str(repo / "recordings" / "fisheye_ros2_calib.txt")},
    )
    summary = run_process(opts)
    assert summary.exit_code == 0 and summary.frames > 0
    with open(out, "rb") as f:
        regions = [m for m in make_reader(f).iter_metadata() if m.name == "spherefast.valid_region"]
    topics = {m.metadata["topic"] for m in regions}
    assert topics == {"/front/image_raw", "/rear/image_raw/compressed"}
    for m in regions:
        assert m.metadata["source"] in ("frames", "calibration")
        assert 0.0 < float(m.metadata["mask_fraction"]) < 1.0
