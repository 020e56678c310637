"""Sphere descriptors through the service (``describe=true`` over loopback Zenoh) and the
``process`` command (``--describe``, read back with mcap's generic decoders)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from service_testing import (
    SIZE_HW,
    DetectionService,
    client,
    free_port,
    noise_image,
    service_config,
    write_calibrations,
)
from test_mcap_fixtures import write_foxglove_pb, write_ros2

from spherefast_service.client import BadRequestError
from spherefast_service.process import EXIT_OK, ProcessOptions, run_process
from spherefast_warp import SphereFast
from spherefast_warp.camera import load as load_camera
from spherefast_warp.features import detect_and_describe

NAME = "sphere-brief-256"


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    return write_calibrations(tmp_path_factory.mktemp("calib"))


@pytest.fixture(scope="module")
def reference(calibs) -> SphereFast:
    return SphereFast(load_camera(calibs["front"]), device="cpu")


def test_describe_over_zenoh(calibs, reference):
    img = noise_image(SIZE_HW, 5)
    want = detect_and_describe(reference, img)
    assert len(want) > 20
    port = free_port()
    with DetectionService(service_config(calibs, port)) as _, client(port) as c:
        got = c.detect("front", img, timeout=20, describe=True)
        np.testing.assert_array_equal(got.xy, want.keypoints.xy)
        np.testing.assert_array_equal(got.descriptors.reshape(-1, 32), want.descriptors)
        np.testing.assert_array_equal(got.angles, want.angles)
        np.testing.assert_array_equal(got.scales, want.keypoints.scales)
        assert got.descriptor == NAME
        plain = c.detect("front", img, timeout=20)  # without describe: the detection, bare
        assert len(plain.xy) >= len(got.xy) and plain.descriptors.size == 0
        assert plain.descriptor == ""
        off = c.detect("front", img, timeout=20, describe=False)
        assert off.descriptors.size == 0
        with pytest.raises(BadRequestError, match="describe must be true or false"):
            c.detect("front", img, timeout=20, describe="maybe")
        # still answering
        assert c.detect("front", img, timeout=20, describe=True).descriptor == NAME


@pytest.mark.parametrize("kind", ["protobuf", "ros2"])
def test_process_describe_writes_decodable_descriptors(tmp_path: Path, calibs, reference, kind):
    imgs = [noise_image(SIZE_HW, 10 + i) for i in range(2)]
    src = tmp_path / "in.mcap"
    topic = "/cam/image_raw" if kind == "ros2" else "/cam/image"
    (write_ros2 if kind == "ros2" else write_foxglove_pb)(src, imgs, topic=topic)
    out = tmp_path / "out.mcap"
    opts = ProcessOptions(
        input=str(src), output=str(out), calib={None: str(calibs["front"])}, device="cpu",
        auto_mask=False, describe=True,
    )  # fmt: skip
    assert run_process(opts, log=None).exit_code == EXIT_OK
    factories = [ProtobufDecoderFactory(), Ros2DecoderFactory()]
    with open(out, "rb") as fh:
        decoded = [
            m.decoded_message
            for m in make_reader(fh, decoder_factories=factories).iter_decoded_messages(
                topics=[f"{topic}/keypoints"]
            )
        ]
    assert len(decoded) == 2
    for img, msg in zip(imgs, decoded):
        want = detect_and_describe(reference, img)
        assert msg.descriptor == NAME
        desc = np.frombuffer(bytes(msg.descriptors), np.uint8).reshape(-1, 32)
        np.testing.assert_array_equal(desc, want.descriptors)
        np.testing.assert_array_equal(np.asarray(msg.angles, np.float32), want.angles)
        assert len(msg.scales) == len(want) > 20
