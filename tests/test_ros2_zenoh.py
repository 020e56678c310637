"""ROS 2 over Zenoh in rmw_zenoh's format: key expressions, tokens, attachments, data.

The formats are checked against the examples printed in rmw_zenoh's docs/design.md (the
``demo_nodes_cpp`` talker, listener and chatter keys). On a loopback Zenoh network
(127.0.0.1 endpoints, multicast scouting off) a stand-in ROS 2 node, built only from
independent parts (rosbags' CDR serialiser and RIHS01 hash, zenoh-ext's serialiser for
the attachment), publishes images and receives keypoints as an rmw_zenoh node would.
"""

from __future__ import annotations

import json
import queue
import re
import time

import numpy as np
import pytest
import zenoh
import zenoh.ext as ze
from loopback import endpoint, free_port, router_session
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from test_mcap_fixtures import SIZE_HW, frames, small_model

from spherefast_service.codec import decode_frame
from spherefast_service.codec.messages import (
    encode_annotations_cdr,
    encode_keypoints_cdr,
    keypoints_message,
)
from spherefast_service.msgs import ANNOTATIONS_TYPE, KEYPOINTS_TYPE, dependencies, load
from spherefast_service.ros2_zenoh import (
    Attachment,
    QoS,
    Ros2Image,
    Ros2Node,
    Ros2ZenohError,
    frame_from_sample,
    liveliness_key,
    parse_topic_key,
    topic_key,
)
from spherefast_warp import SphereFast

# From rmw_zenoh docs/design.md (demo_nodes_cpp examples).
STRING = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
DOC_LISTENER_NODE = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DOC_LISTENER_SUB = (
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING}/::,10:,:,:,,"
)
DOC_TALKER_PUB = (
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING}/::,7:,:,:,,"
)
TIMEOUT = 10.0


@pytest.fixture(scope="module")
def store():
    ts = get_typestore(Stores.ROS2_JAZZY)
    for top in (KEYPOINTS_TYPE, ANNOTATIONS_TYPE):
        for name in (top, *dependencies(top)):
            if name not in ts.types:
                ts.register(get_types_from_msg(load(name).text, name))
    return ts


@pytest.fixture
def network():
    """A router on loopback and a function that opens peers connected to it."""
    port = free_port()
    router = router_session(port)
    peers: list[zenoh.Session] = []

    def peer() -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        peers.append(zenoh.open(conf))
        return peers[-1]

    yield peer
    for s in reversed(peers):
        s.close()
    router.close()


def test_key_expressions_are_the_design_documents() -> None:
    assert topic_key(0, "/chatter", "std_msgs/msg/String", STRING) == (
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING}"
    )
    assert topic_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING) == (
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING}"
    )
    assert parse_topic_key(f"2/robot1/chatter/std_msgs::msg::dds_::String_/{STRING}") == (
        2,
        "/robot1/chatter",
        "std_msgs/msg/String",
        STRING,
    )
    zid_l, zid_t = "aac3178e146ba6f1fc6e6a4085e77f21", "8b20917502ee955ac4476e0266340d5c"
    assert liveliness_key(2, zid_l, 0, 0, "NN", "listener") == DOC_LISTENER_NODE
    assert (
        liveliness_key(
            2,
            zid_l,
            0,
            10,
            "MS",
            "listener",
            topic="/chatter",
            type_name="std_msgs/msg/String",
            hash_=STRING,
            qos=QoS(depth=10),
        )
        == DOC_LISTENER_SUB
    )
    assert (
        liveliness_key(
            2,
            zid_t,
            0,
            10,
            "MP",
            "talker",
            topic="/chatter",
            type_name="std_msgs/msg/String",
            hash_=STRING,
            qos=QoS(depth=7),
        )
        == DOC_TALKER_PUB
    )


@pytest.mark.parametrize(
    ("qos", "want"),
    [
        (QoS(depth=42), "::,:,:,:,,"),  # every value rmw_zenoh's default
        (QoS(reliable=False, transient_local=True, keep_all=True, depth=5), "2:1:2,5:,:,:,,"),
    ],
)
def test_qos_leaves_rmw_zenoh_defaults_empty(qos: QoS, want: str) -> None:
    assert qos.keyexpr() == want


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: topic_key(0, "front/image", "sensor_msgs/msg/Image"), "not a fully qualified"),
        (lambda: topic_key(0, "/front/", "sensor_msgs/msg/Image"), "not a fully qualified"),
        (lambda: parse_topic_key("spherefast/front/image"), "not an rmw_zenoh topic key"),
        (lambda: liveliness_key(0, "z", 0, 0, "NN", "bad-name"), "not a valid ROS 2 name"),
        (lambda: liveliness_key(0, "z", 0, 1, "MP", "n"), "needs a topic and a type"),
        (lambda: Attachment.decode(b"\x01\x02"), "not rmw_zenoh's"),
    ],
)
def test_bad_names_and_keys_are_refused(call, match: str) -> None:
    with pytest.raises(Ros2ZenohError, match=match):
        call()


def test_attachment_is_zenoh_ext_serialisation_of_seq_time_gid() -> None:
    gid = bytes(range(16))
    want = ze.z_serialize((ze.Int64(5), ze.Int64(1_700_000_000_000_000_001), gid)).to_bytes()
    assert Attachment(5, 1_700_000_000_000_000_001, gid).encode() == want
    assert Attachment.decode(want) == Attachment(5, 1_700_000_000_000_000_001, gid)
    older = ze.z_serialize(
        ("sequence_number", ze.Int64(9), "source_timestamp", ze.Int64(8), "source_gid", gid)
    ).to_bytes()
    assert Attachment.decode(older) == Attachment(9, 8, gid)


def _ros_image(store, img: np.ndarray, stamp_ns: int) -> bytes:
    """sensor_msgs/msg/Image CDR from rosbags (not from our encoder)."""
    t = store.types
    msg = t["sensor_msgs/msg/Image"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
            frame_id="front_optical",
        ),
        height=img.shape[0],
        width=img.shape[1],
        encoding="mono8",
        is_bigendian=0,
        step=img.shape[1],
        data=img.ravel(),
    )
    return bytes(store.serialize_cdr(msg, "sensor_msgs/msg/Image"))


class _RosNode:
    """A stand-in rmw_zenoh node: rosbags for CDR and hashes, zenoh-ext for attachments."""

    def __init__(self, session: zenoh.Session, store) -> None:
        self.session, self.store = session, store
        self.gid = bytes(range(100, 116))

    def key(self, topic: str, type_name: str) -> str:
        pkg, _, name = type_name.split("/")
        return f"0/{topic.strip('/')}/{pkg}::msg::dds_::{name}_/{self.store.hash_rihs01(type_name)}"

    def publisher(self, topic: str, type_name: str) -> zenoh.Publisher:
        return self.session.declare_publisher(self.key(topic, type_name))

    def put(self, pub: zenoh.Publisher, payload: bytes, seq: int) -> None:
        att = ze.z_serialize((ze.Int64(seq), ze.Int64(time.time_ns()), self.gid))
        pub.put(payload, attachment=att)


def _wait_matched(pub: zenoh.Publisher) -> None:
    changes: queue.Queue = queue.Queue()
    listener = pub.declare_matching_listener(lambda status: changes.put(status.matching))
    try:
        while not pub.matching_status.matching:
            changes.get(timeout=TIMEOUT)
    finally:
        listener.undeclare()


def test_subscriber_decodes_an_rmw_zenoh_image(network, store) -> None:
    ros = _RosNode(network(), store)
    got: queue.Queue[Ros2Image] = queue.Queue()
    samples: queue.Queue[zenoh.Sample] = queue.Queue()
    img = frames(1)[0]
    with Ros2Node(network(), "spherefast") as node:
        node.create_image_subscription("/front/image_raw", got.put)
        raw = node.create_subscription("/front/image_raw", "sensor_msgs/msg/Image", samples.put)
        assert raw.key == "0/front/image_raw/sensor_msgs::msg::dds_::Image_/*"
        pub = ros.publisher("/front/image_raw", "sensor_msgs/msg/Image")
        _wait_matched(pub)
        ros.put(pub, _ros_image(store, img, 1_700_000_000_000_000_042), seq=7)
        image = got.get(timeout=TIMEOUT)
        sample = samples.get(timeout=TIMEOUT)
    np.testing.assert_array_equal(image.image, img)
    assert (image.topic, image.stamp_ns, image.frame_id, image.encoding) == (
        "/front/image_raw",
        1_700_000_000_000_000_042,
        "front_optical",
        "mono8",
    )
    assert image.attachment is not None
    assert (image.attachment.sequence, image.attachment.gid) == (7, ros.gid)
    payload, encoding, att = frame_from_sample(sample)  # a frame of the service, as is
    assert payload == sample.payload.to_bytes()
    assert encoding == "application/cdr;sensor_msgs/msg/Image"
    assert att.stamp_ns == image.attachment.timestamp_ns
    frame = decode_frame(payload, encoding, sequence=att.sequence)
    np.testing.assert_array_equal(frame.image, img)
    assert (frame.sequence, frame.stamp_ns, frame.frame_id) == (
        7,
        1_700_000_000_000_000_042,
        "front_optical",
    )


def test_publisher_reaches_an_rmw_zenoh_subscriber_and_the_graph(network, store) -> None:
    ros_session = network()
    ros = _RosNode(ros_session, store)
    got: queue.Queue[zenoh.Sample] = queue.Queue()
    sub = ros_session.declare_subscriber(
        ros.key("/front/image_raw/keypoints", KEYPOINTS_TYPE), got.put
    )
    tokens: queue.Queue[zenoh.Sample] = queue.Queue()
    watch = ros_session.liveliness().declare_subscriber("@ros2_lv/0/**", tokens.put)
    kps = SphereFast(small_model(), device="cpu").detect(frames(1)[0])
    msg = keypoints_message(kps, frame_id="front_optical", stamp_ns=123, settings={"n": 9})
    node = Ros2Node(network(), "spherefast")
    pub = node.create_publisher("/front/image_raw/keypoints", KEYPOINTS_TYPE)
    assert pub.wait_for_subscribers(TIMEOUT)
    assert pub.publish(encode_keypoints_cdr(msg), timestamp_ns=456) == 1
    sample = got.get(timeout=TIMEOUT)
    ros_msg = store.deserialize_cdr(sample.payload.to_bytes(), KEYPOINTS_TYPE)
    np.testing.assert_array_equal(ros_msg.positions.reshape(-1, 2), kps.xy)
    np.testing.assert_array_equal(ros_msg.scores, kps.scores)
    assert (ros_msg.header.frame_id, ros_msg.height, ros_msg.width) == ("front_optical", *SIZE_HW)
    seq, stamp, gid = ze.z_deserialize(tuple[ze.Int64, ze.Int64, bytes], sample.attachment)
    assert (seq, stamp, gid) == (1, 456, pub.gid)
    assert sample.encoding == zenoh.Encoding.APPLICATION_CDR
    # The ROS graph: rmw_zenoh's graph cache reads these tokens (liveliness subscriber).
    zid = str(node.session.zid())
    want_node = f"@ros2_lv/0/{zid}/{node.node_id}/{node.node_id}/NN/%/%/spherefast"
    want_pub = (
        f"@ros2_lv/0/{zid}/{node.node_id}/"
        r"\d+/MP/%/%/spherefast/%front%image_raw%keypoints/"
        f"spherefast_msgs::msg::dds_::Keypoints_/{store.hash_rihs01(KEYPOINTS_TYPE)}/"
        "::,10:,:,:,,"
    )
    seen: set[str] = set()
    while not (want_node in seen and any(re.fullmatch(want_pub, k) for k in seen)):
        s = tokens.get(timeout=TIMEOUT)
        if s.kind == zenoh.SampleKind.PUT:
            seen.add(str(s.key_expr))
    assert pub.token_key in seen
    node.close()
    gone = set()
    while len(gone) < 2:  # the node's and the publisher's tokens are withdrawn
        s = tokens.get(timeout=TIMEOUT)
        if s.kind == zenoh.SampleKind.DELETE:
            gone.add(str(s.key_expr))
    assert node.token_key in gone and pub.token_key in gone
    watch.undeclare()
    sub.undeclare()


def test_rmw_zenoh_publisher_gets_keypoints_and_annotations(network, store) -> None:
    """End to end: images in from a ROS 2 node, detections out to it, over rmw_zenoh keys."""
    ros_session = network()
    ros = _RosNode(ros_session, store)
    results: dict[str, queue.Queue] = {t: queue.Queue() for t in (KEYPOINTS_TYPE, ANNOTATIONS_TYPE)}
    subs = [
        ros_session.declare_subscriber(ros.key(f"/front/image_raw/{leaf}", t), results[t].put)
        for leaf, t in (("keypoints", KEYPOINTS_TYPE), ("annotations", ANNOTATIONS_TYPE))
    ]
    det = SphereFast(small_model(), device="cpu")
    images: queue.Queue[Ros2Image] = queue.Queue()
    imgs = frames(3)
    with Ros2Node(network(), "spherefast") as node:
        node.create_image_subscription("/front/image_raw", images.put)
        out_kp = node.create_publisher("/front/image_raw/keypoints", KEYPOINTS_TYPE)
        out_ann = node.create_publisher("/front/image_raw/annotations", ANNOTATIONS_TYPE)
        assert out_kp.wait_for_subscribers(TIMEOUT) and out_ann.wait_for_subscribers(TIMEOUT)
        pub = ros.publisher("/front/image_raw", "sensor_msgs/msg/Image")
        _wait_matched(pub)
        for i, img in enumerate(imgs):
            ros.put(pub, _ros_image(store, img, 1000 + i), seq=i + 1)
            got = images.get(timeout=TIMEOUT)  # the service side: detect and publish
            kps = det.detect(got.image)
            msg = keypoints_message(
                kps,
                frame_id=got.frame_id,
                stamp_ns=got.stamp_ns,
                sequence=got.attachment.sequence if got.attachment else 0,
            )
            out_kp.publish(encode_keypoints_cdr(msg))
            out_ann.publish(encode_annotations_cdr(kps.xy, got.stamp_ns))
        for i, img in enumerate(imgs):
            ref = det.detect(img)
            kp = store.deserialize_cdr(
                results[KEYPOINTS_TYPE].get(timeout=TIMEOUT).payload.to_bytes(), KEYPOINTS_TYPE
            )
            np.testing.assert_array_equal(kp.positions.reshape(-1, 2), ref.xy)
            assert (kp.header.stamp.nanosec, kp.sequence) == (1000 + i, i + 1)
            ann = store.deserialize_cdr(
                results[ANNOTATIONS_TYPE].get(timeout=TIMEOUT).payload.to_bytes(), ANNOTATIONS_TYPE
            )
            np.testing.assert_allclose([(p.x, p.y) for p in ann.points[0].points], ref.xy + 0.5)
    for s in subs:
        s.undeclare()


def test_serve_takes_a_ros2_image_topic_and_answers_on_rmw_zenoh_keys(tmp_path, store) -> None:
    """`serve --ros-topic front=/front/image_raw`: a ROS 2 node on rmw_zenoh gets keypoints."""
    from service_testing import noise_image, write_calibrations

    from spherefast_service.config import load_config
    from spherefast_service.node import DetectionService
    from spherefast_warp.camera import load as load_camera

    calibs = write_calibrations(tmp_path)
    model = load_camera(calibs["front"])
    port = free_port()
    flags = {
        "zenoh.listen": [endpoint(port)],
        "zenoh.multicast_scouting": False,
        "device": "cpu",
        "detector.auto_mask": False,
    }
    config = load_config(
        cameras=[("front", str(calibs["front"]))],
        overrides=flags,
        ros_topics=[("front", "/front/image_raw")],
    )
    assert config.cameras[0].ros_topic == "/front/image_raw"
    img = noise_image(model.size_hw, 3)
    with DetectionService(config):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as ros_session:
            ros = _RosNode(ros_session, store)
            got: queue.Queue = queue.Queue()
            sub = ros_session.declare_subscriber(
                ros.key("/front/image_raw/keypoints", KEYPOINTS_TYPE), got.put
            )
            pub = ros.publisher("/front/image_raw", "sensor_msgs/msg/Image")
            _wait_matched(pub)
            ros.put(pub, _ros_image(store, img, 4321), seq=1)
            kp = store.deserialize_cdr(got.get(timeout=TIMEOUT).payload.to_bytes(), KEYPOINTS_TYPE)
            sub.undeclare()
    ref = SphereFast(model, device="cpu").detect(img)
    assert len(ref) > 0
    np.testing.assert_array_equal(kp.positions.reshape(-1, 2), ref.xy)
    assert kp.header.stamp.nanosec == 4321
