"""Limits of the service: message size, bursts beyond every queue, a full disk.

Issue 17 items 7, 8 and the recorder part of 13. Before: one 300 MB query took the service
from 219 MB to 1.74 GB resident (Zenoh accepted 1 GiB messages and the payload was copied
before any check); of 3,000 burst queries 808 got no reply at all (dropped when the
control queue was full); a full disk while recording logged a traceback per frame and
exited 0 with an unfinalised file.
"""

from __future__ import annotations

import collections
import json
import resource
import signal
import threading
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader
from service_testing import (
    SIZE_HW,
    DetectionService,
    GatedFactory,
    ServiceProcess,
    client,
    endpoint,
    free_port,
    noise_image,
    serve_args,
    service_config,
    wait_for,
    write_calibrations,
)

from spherefast_service import node as node_mod
from spherefast_service.client import TooLargeError
from spherefast_service.codec import RAW_ENCODING, decode_error, encode_raw_frame
from spherefast_service.node import frame_limit
from spherefast_service.zenoh_config import MIN_RX_MESSAGE_BYTES
from spherefast_warp import SphereFast
from spherefast_warp.camera import load as load_camera


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    return write_calibrations(tmp_path_factory.mktemp("calib"))


def raw_session(port: int, *, shm: bool = False) -> zenoh.Session:
    """A plain peer (no spherefast client), shared memory off: what a remote host sends."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
    return zenoh.open(conf)


def error_codes(replies) -> list[str]:
    return [decode_error(r.err.payload.to_bytes())[0] for r in replies if r.err is not None]


# Item 7: message size bounded by the cameras -----------------------------------------


def test_frame_limit_follows_the_camera():
    assert frame_limit((240, 320)) == 2 * 240 * 320 * 3 + 65536
    assert MIN_RX_MESSAGE_BYTES == 4 << 20


def test_huge_queries_leave_the_service_bounded_and_get_too_large(calibs):
    """64 MiB at a 320x240 camera: Zenoh's link (limit 4 MiB here) drops it; 3 MiB gets a
    ``too_large`` reply before the payload is copied; the client refuses 64 MiB itself.
    The service's peak resident memory grows by much less than one such query."""
    port = free_port()
    front = calibs["front"]
    reference = SphereFast(load_camera(front), device="cpu")
    img = noise_image(SIZE_HW, 1)
    with ServiceProcess(serve_args({"front": front}, port)) as svc, client(port) as c:
        svc.wait_ready()
        assert len(c.detect("front", img, timeout=30)) == len(reference.detect(img))
        info = c.info("front")
        limit = info["limits"]["max_frame_bytes"]
        assert limit == frame_limit(SIZE_HW)
        peak_before = svc.status("VmHWM")
        with raw_session(port) as s:
            huge = bytes(64 << 20)
            for _ in range(3):  # dropped by the link: no reply, only Zenoh's own timeout
                replies = list(s.get("spherefast/v1/front/detect", payload=huge, timeout=3))
                assert [r.ok for r in replies if r.ok is not None] == []
                assert error_codes(replies) == ["unknown"]  # the "Timeout" of the get
            s.put("spherefast/v1/front/image", huge)
            big = bytes(3 << 20)  # under the link limit, over the camera's
            replies = list(s.get("spherefast/v1/front/detect", payload=big, timeout=10))
            assert error_codes(replies) == ["too_large"]
            assert (
                f"more than the {limit} camera 'front' accepts"
                in (decode_error(replies[0].err.payload.to_bytes())[1])
            )
            s.put("spherefast/v1/front/image", big)
        with pytest.raises(TooLargeError, match=r"\(not sent\)"):
            c.detect("front", huge, encoding=RAW_ENCODING, timeout=30)
        grown = svc.status("VmHWM") - peak_before
        assert grown < 24 << 20, f"peak RSS grew by {grown / 2**20:.0f} MiB"
        assert len(c.detect("front", img, timeout=30)) == len(reference.detect(img))
        stats = wait_for(
            lambda: (st := c.info("front")["stats"]).get("errors.too_large", 0) >= 2 and st,
            what="the refusals counted",
        )
        assert stats.get("stream_frames", 0) == 0  # neither stream frame reached a worker
        print(f"peak RSS +{grown / 2**20:.1f} MiB after 3 x 64 MiB + 3 MiB queries and puts")
        assert svc.stop(signal.SIGTERM) == 0


# Item 8: a reply for every query ---------------------------------------------------


@pytest.fixture
def small_control_queue(monkeypatch):
    monkeypatch.setattr(node_mod, "_CONTROL_QUEUE", 8)


def test_a_burst_past_the_control_queue_gets_a_reply_for_every_query(calibs, small_control_queue):
    port = free_port()
    factory = GatedFactory()
    cfg = service_config({"front": calibs["front"]}, port, request_queue=1)
    with DetectionService(cfg, detector_factory=factory) as svc, raw_session(port) as s:
        det = factory.detectors["front"]
        release = threading.Event()
        real_info = svc.camera_info

        def slow_info(cam_id):  # holds the control thread, so its queue fills
            release.wait(30)
            return real_info(cam_id)

        svc.camera_info = slow_info
        det.gate.clear()
        frame = encode_raw_frame(noise_image(SIZE_HW, 0))
        try:
            first = s.get(
                "spherefast/v1/front/detect", payload=frame, encoding=RAW_ENCODING, timeout=60
            )
            det.entered.get(timeout=10)  # the one request slot is taken
            handles = [s.get("spherefast/v1/front/info", timeout=60) for _ in range(40)]
            handles += [
                s.get(
                    "spherefast/v1/front/detect", payload=frame, encoding=RAW_ENCODING, timeout=60
                )
                for _ in range(40)
            ]
            handles += [
                s.get("spherefast/v1/nope/detect", payload=frame, encoding=RAW_ENCODING, timeout=60)
                for _ in range(20)
            ]
        finally:
            release.set()
            det.gate.set()
        replies = [list(h) for h in [first, *handles]]
    assert [len(r) for r in replies] == [1] * 101  # every query: exactly one reply
    first_ok = replies[0][0].ok
    assert first_ok is not None
    info = [r[0] for r in replies[1:41]]
    assert {c for c in error_codes(info)} <= {"busy"}
    # The queued ones are answered, the rest refused: how many of each depends on how the
    # info and detect refusals interleave in the 8-slot queue.
    assert 1 <= sum(r.ok is not None for r in info) < 40
    assert set(error_codes([r[0] for r in replies[41:81]])) == {"busy"}
    assert set(error_codes([r[0] for r in replies[81:]])) <= {"busy", "unknown_camera"}


@pytest.mark.slow
def test_bursts_of_3000_queries_all_get_replies(calibs):
    """The issue's burst, at the default limits: 3,000 info queries, then 3,000 small
    detect queries, all sent before the first reply is read. Before: 808 and 680 of them
    got no reply at all."""
    port = free_port()
    cfg = service_config({"front": calibs["front"]}, port)
    frame = encode_raw_frame(noise_image((24, 32), 0))  # small: size_mismatch, cheap
    counts = {}
    with DetectionService(cfg), raw_session(port) as s:
        for leaf, payload in (("info", None), ("detect", frame)):
            handles = [
                s.get(
                    f"spherefast/v1/front/{leaf}",
                    payload=payload,
                    encoding=RAW_ENCODING,
                    timeout=120,
                )
                for _ in range(3000)
            ]
            replies = [list(h) for h in handles]
            got = collections.Counter(
                "ok" if r[0].ok is not None else decode_error(r[0].err.payload.to_bytes())[0]
                for r in replies
                if r
            )
            counts[leaf] = dict(got, unanswered=sum(not r for r in replies))
            assert sum(len(r) for r in replies) == 3000 and counts[leaf]["unanswered"] == 0
    assert set(counts["detect"]) <= {"size_mismatch", "busy", "unanswered"}
    print(f"3000-query bursts: {counts}")


# Item 13: a full disk while recording --------------------------------------------


def recovered(path: Path) -> list[int]:
    """Keypoint sequences in the complete records of ``path``, read front to back."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    seqs: list[int] = []
    with open(path, "rb") as fh:
        try:
            for _, ch, m in NonSeekingReader(fh).iter_messages(log_time_order=False):
                if ch.topic.endswith("keypoints"):
                    seqs.append(m.sequence)
        except (McapError, EOFError, ValueError):
            pass
    return seqs


def _ignore_sigxfsz() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit: EFBIG instead


def test_full_disk_while_recording_is_said_once_exits_1_and_finalises(calibs, tmp_path):
    """The file-size limit of the running service is lowered under it (``prlimit``), as
    a disk filling up: one error line, detection goes on, exit status 1, and the file
    ends at its last flush with a footer (every reader reads it)."""
    port = free_port()
    out = tmp_path / "rec.mcap"
    args = serve_args({"front": calibs["front"]}, port, "--record", str(out))
    images = [noise_image(SIZE_HW, s) for s in range(4)]
    answered = []
    with ServiceProcess(args, preexec_fn=_ignore_sigxfsz) as svc, client(port) as c:
        svc.wait_ready()

        def ask() -> None:
            seq = len(answered)
            answered.append(c.detect("front", images[seq % 4], sequence=seq, timeout=30).sequence)

        for _ in range(3):
            ask()
        # Frames on disk in complete records (a flush, or a full chunk), read front to back.
        on_disk = wait_for(
            lambda: len(recovered(out)) >= 3 or ask(), timeout=60, what="frames on disk"
        ) and len(recovered(out))
        flushed = out.stat().st_size
        resource.prlimit(svc.pid, resource.RLIMIT_FSIZE, (flushed + 20_000, flushed + 20_000))
        for _ in range(40):  # keeps answering whether or not it can record
            ask()
        svc.wait_for_line("recording to", timeout=30)
        for _ in range(10):
            ask()
        code = svc.stop(signal.SIGINT)
    text = "".join(svc.output)
    assert code == 1, text
    assert text.count("recording to") == 1 and "File too large" in text
    assert "Traceback" not in text
    assert "is incomplete" in text and "were not recorded" in text
    assert answered == list(range(len(answered)))
    with open(out, "rb") as fh:  # the seeking reader: footer present, no exception
        reader = make_reader(fh)
        seqs = [m.sequence for _, ch, m in reader.iter_messages() if ch.topic.endswith("keypoints")]
    assert on_disk <= len(seqs) < len(answered)  # nothing that was on disk is lost
    assert seqs == answered[: len(seqs)]
    assert out.stat().st_size <= flushed + 20_000
    print(f"recorded {len(seqs)} of {len(answered)} answered frames before the disk filled")


def test_recorder_salvage_cuts_back_to_the_last_flush(tmp_path: Path, monkeypatch):
    """Unit level: the recorder's first write error sticks and close() finalises the
    file at its last good flush (RecorderError says so)."""
    import builtins
    import errno
    import io
    import os

    from spherefast_service.recorder import KeypointRecorder, RecorderError

    real_open = builtins.open
    budget = {"left": 1 << 30}

    class Disk(io.FileIO):
        def write(self, b):  # type: ignore[override]
            if budget["left"] <= 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            n = super().write(bytes(b)[: budget["left"]])
            budget["left"] -= n
            return n

    def fake_open(file, mode="r", *a, **kw):
        if mode == "wb" and str(file).endswith("rec.mcap"):
            return io.BufferedWriter(Disk(file, "w"))
        return real_open(file, mode, *a, **kw)

    monkeypatch.setattr(builtins, "open", fake_open)
    path = tmp_path / "rec.mcap"
    rec = KeypointRecorder(path, flush_interval_s=0.0)
    rec.add_metadata("m", {"a": "b"})
    rec._maybe_flush()
    good = path.stat().st_size
    budget["left"] = 10  # the disk fills: 10 bytes of the next record land, then ENOSPC
    with pytest.raises(OSError, match="No space left"):
        rec.add_metadata("n", {"c": "d" * 20_000})
    budget["left"] = 1 << 30  # space again: the error sticks all the same
    with pytest.raises(OSError, match="No space left"):
        rec.add_metadata("o", {})
    with pytest.raises(RecorderError, match="ends after its last complete record"):
        rec.close()
    rec.close()  # idempotent
    assert good < path.stat().st_size <= good + 64  # the torn record gone, a footer added
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is None
        assert list(reader.iter_messages()) == []
        assert [m.name for m in reader.iter_metadata()] == ["m"]
