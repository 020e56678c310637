"""ROS 2 over Zenoh without a bridge: speak rmw_zenoh's wire format directly.

A ROS 2 node on ``rmw_zenoh_cpp`` publishes a topic as Zenoh puts and announces itself
with liveliness tokens. This module does both sides in Python, so that the service takes
images from, and publishes keypoints and annotations to, ROS 2 nodes on the same Zenoh
network (``ros2 topic echo`` on the robot sees them; no DDS, no zenoh-bridge-ros2dds).

Wire format (rmw_zenoh ``docs/design.md``; ``liveliness_utils.cpp``, ``qos.cpp``,
``attachment_helpers.cpp``):

* data key expression: ``<domain_id>/<fully qualified topic name without the leading
  slash>/<DDS type name>/<type hash>``, e.g.
  ``0/front/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_d31d41a9...``; the type hash
  is RIHS01 (:mod:`spherefast_service.msgs.rihs01`); a subscriber here puts ``*`` in its
  place, so any definition's hash is accepted and the payload decides;
* payload: the CDR serialisation with its 4-byte encapsulation header
  (:mod:`spherefast_service.codec.cdr`);
* attachment (33 bytes): sequence number int64 LE, source timestamp int64 LE (ns since
  the Unix epoch), one byte with the GID length (16), the publisher's 16-byte GID;
* liveliness tokens, in the hermetic ``@ros2_lv`` prefix: a node
  ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>`` and each
  publisher (``MP``) or subscription (``MS``)
  ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/<namespace>/<node>/<topic>/<type>/
  <hash>/<qos>``, names "mangled" (every ``/`` replaced by ``%``; an empty namespace or
  enclave is ``%``), QoS as rmw_zenoh's ``qos_to_keyexpr``: ``<reliability>:<durability>:
  <history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>`` with
  every value equal to rmw_zenoh's default left empty (defaults: reliable, volatile, keep
  last 42, infinite durations, automatic liveliness), e.g. ``::,10:,:,:,,``.

rmw_zenoh's GID is the XXH3-128 hash of the entity's liveliness key expression; here it
is BLAKE2b-128 of the same text (readers treat a GID as opaque bytes; it only has to be
unique and stable). Versions of rmw_zenoh before its attachment became the fixed layout
above sent ``sequence_number``/``source_timestamp``/``source_gid`` key-value pairs: such
attachments are read too (:meth:`Attachment.decode`).

References:
    ros2/rmw_zenoh, docs/design.md ("Topic and Service name mapping to Zenoh key
    expressions", "Graph Cache", "Publishers"); REP 2011 (type hashes).
"""

from __future__ import annotations

import hashlib
import itertools
import queue
import re
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from .codec import (
    ROS_COMPRESSED_ENCODING,
    ROS_RAW_ENCODING,
    CodecError,
    WireAttachment,
    decode_compressed_image,
    decode_raw_image,
)
from .codec.messages import decode_compressed_image_cdr, decode_image_cdr
from .msgs import COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, dds_type_name, type_hash

LIVELINESS_PREFIX = "@ros2_lv"
GID_SIZE = 16
_ATTACHMENT = struct.Struct("<qqB")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_TOPIC = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)+$")
_ids = itertools.count(1)  # rmw_zenoh numbers nodes and entities per context; unique here


class Ros2ZenohError(ValueError):
    """A name, key expression or attachment that is not rmw_zenoh's format."""


# Names and key expressions -------------------------------------------------------------


def mangle(name: str) -> str:
    """A name with every ``/`` replaced by ``%`` (``%`` alone for an empty or root name).

    Example:
        >>> mangle("/front/image_raw"), mangle("/")
        ('%front%image_raw', '%')
    """
    return name.replace("/", "%") or "%"


def check_topic(topic: str) -> str:
    """``topic`` if it is a fully qualified ROS 2 name (``/a/b``), else raise.

    Raises:
        Ros2ZenohError: a relative name, an empty token, a trailing ``/`` or bad characters.
    """
    if not _TOPIC.match(topic):
        raise Ros2ZenohError(
            f"topic {topic!r} is not a fully qualified ROS 2 name like '/front/image_raw'"
        )
    return topic


def topic_key(domain_id: int, topic: str, type_name: str, hash_: str = "*") -> str:
    """The data key expression of ``topic`` (``hash_="*"``: any type hash).

    Example:
        >>> topic_key(0, "/front/image_raw", "sensor_msgs/msg/Image")
        '0/front/image_raw/sensor_msgs::msg::dds_::Image_/*'
    """
    return f"{int(domain_id)}/{check_topic(topic)[1:]}/{dds_type_name(type_name)}/{hash_}"


def parse_topic_key(key: str) -> tuple[int, str, str, str]:
    """``(domain_id, topic, ROS type name, type hash)`` of a data key expression.

    Raises:
        Ros2ZenohError: a key that is not ``<domain>/<topic>/<pkg>::msg::dds_::<T>_/<hash>``.

    Example:
        >>> parse_topic_key("0/front/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_ab")
        (0, '/front/image_raw', 'sensor_msgs/msg/Image', 'RIHS01_ab')
    """
    parts = str(key).split("/")
    m = re.match(r"^(\w+)::(\w+)::dds_::(\w+)_$", parts[-2]) if len(parts) >= 4 else None
    if m is None or not parts[0].isdigit():
        raise Ros2ZenohError(f"{key!r} is not an rmw_zenoh topic key expression")
    return int(parts[0]), "/" + "/".join(parts[1:-2]), "/".join(m.groups()), parts[-1]


@dataclass(frozen=True)
class QoS:
    """The QoS of a publisher or subscription, as its liveliness token states it.

    Attributes:
        reliable: RELIABLE (True) or BEST_EFFORT.
        transient_local: TRANSIENT_LOCAL durability (late joiners get history) or VOLATILE.
        keep_all: KEEP_ALL history, else KEEP_LAST ``depth``.
        depth: history depth.
    """

    reliable: bool = True
    transient_local: bool = False
    keep_all: bool = False
    depth: int = 10

    def keyexpr(self) -> str:
        """rmw_zenoh's ``qos_to_keyexpr``: values equal to its defaults are left empty.

        Example:
            >>> QoS(depth=7).keyexpr()
            '::,7:,:,:,,'
        """
        reliability = "" if self.reliable else "2"  # RMW_QOS_POLICY_RELIABILITY_BEST_EFFORT
        durability = "1" if self.transient_local else ""  # ..._DURABILITY_TRANSIENT_LOCAL
        history = "2" if self.keep_all else ""  # RMW_QOS_POLICY_HISTORY_KEEP_ALL
        depth = "" if self.depth == 42 else str(self.depth)
        return f"{reliability}:{durability}:{history},{depth}:,:,:,,"


def liveliness_key(
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    node: str,
    *,
    namespace: str = "/",
    enclave: str = "/",
    topic: str | None = None,
    type_name: str | None = None,
    hash_: str | None = None,
    qos: QoS | None = None,
) -> str:
    """The liveliness token key of a node (``kind="NN"``) or of an ``MP``/``MS`` entity.

    Raises:
        Ros2ZenohError: a bad node or topic name, or an entity without topic and type.

    Example:
        >>> key = liveliness_key(2, "8b2091", 0, 10, "MP", "talker", topic="/chatter",
        ...                      type_name="std_msgs/msg/String", hash_="RIHS01_df66",
        ...                      qos=QoS(depth=7))
        >>> key.split("/")
        ['@ros2_lv', '2', '8b2091', '0', '10', 'MP', '%', '%', 'talker', '%chatter', \
'std_msgs::msg::dds_::String_', 'RIHS01_df66', '::,7:,:,:,,']
    """
    if not _NAME.match(node):
        raise Ros2ZenohError(f"node name {node!r} is not a valid ROS 2 name")
    parts = [
        LIVELINESS_PREFIX,
        str(int(domain_id)),
        zid,
        str(node_id),
        str(entity_id),
        kind,
        mangle(enclave),
        mangle(namespace),
        node,
    ]
    if kind != "NN":
        if topic is None or type_name is None:
            raise Ros2ZenohError(f"a {kind} token needs a topic and a type")
        parts += [
            mangle(check_topic(topic)),
            dds_type_name(type_name),
            hash_ or type_hash(type_name),
            (qos or QoS()).keyexpr(),
        ]
    return "/".join(parts)


# Attachment -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every sample: sequence number, source time, publisher GID.

    Example:
        >>> a = Attachment(3, 1_700_000_000_000_000_000, bytes(range(16)))
        >>> len(a.encode()), Attachment.decode(a.encode()) == a
        (33, True)
    """

    sequence: int
    timestamp_ns: int
    gid: bytes = field(default=bytes(GID_SIZE))

    def encode(self) -> bytes:
        return _ATTACHMENT.pack(self.sequence, self.timestamp_ns, len(self.gid)) + self.gid

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Attachment:
        """Read the fixed 33-byte layout, or the older key-value form.

        Raises:
            Ros2ZenohError: neither form.
        """
        data = bytes(data)
        if len(data) == _ATTACHMENT.size + GID_SIZE and data[16] == GID_SIZE:
            seq, stamp, _ = _ATTACHMENT.unpack_from(data)
            return cls(seq, stamp, data[_ATTACHMENT.size :])
        return cls._decode_pairs(data)

    @classmethod
    def _decode_pairs(cls, data: bytes) -> Attachment:
        # zenoh-ext serialisation of ("sequence_number", int64, "source_timestamp", int64,
        # "source_gid", bytes): strings and bytes are LEB128-length-prefixed.
        values: dict[str, Any] = {}
        pos = 0
        try:
            while pos < len(data):
                n, pos = _leb128(data, pos)
                name = data[pos : pos + n].decode()
                pos += n
                if name == "source_gid":
                    n, pos = _leb128(data, pos)
                    values[name] = data[pos : pos + n]
                    pos += n
                else:
                    (values[name],) = struct.unpack_from("<q", data, pos)
                    pos += 8
            return cls(values["sequence_number"], values["source_timestamp"], values["source_gid"])
        except (KeyError, UnicodeDecodeError, struct.error) as exc:
            raise Ros2ZenohError(
                f"attachment of {len(data)} bytes is not rmw_zenoh's ({type(exc).__name__})"
            ) from None


def _leb128(data: bytes, pos: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if pos >= len(data) or shift > 63:
            raise struct.error("truncated length")
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, pos


# Images from a ROS 2 topic ---------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Ros2Image:
    """An image received from a ROS 2 topic.

    Attributes:
        topic: the fully qualified topic name.
        image: uint8 ``[H, W]`` or ``[H, W, 3]`` BGR (what the detector takes).
        stamp_ns: the header stamp; frame_id: the header frame.
        encoding: the pixel encoding (raw) or compression format (compressed).
        attachment: rmw_zenoh's attachment (sequence number, source time, GID), if any.
    """

    topic: str
    image: np.ndarray = field(repr=False)
    stamp_ns: int
    frame_id: str
    encoding: str
    attachment: Attachment | None


def _attachment(sample: zenoh.Sample) -> Attachment | None:
    if sample.attachment is None:
        return None
    try:
        return Attachment.decode(sample.attachment.to_bytes())
    except Ros2ZenohError:
        return None  # the payload is still usable; the attachment is metadata


def image_from_sample(sample: zenoh.Sample) -> Ros2Image:
    """Decode a ``sensor_msgs/msg/Image`` or ``CompressedImage`` sample (by its key).

    Raises:
        Ros2ZenohError: the key is not an image topic's.
        CodecError: the payload does not decode (``bad_frame``, ``unsupported_encoding``...).
    """
    _, topic, type_name, _ = parse_topic_key(str(sample.key_expr))
    payload = sample.payload.to_bytes()
    if type_name == IMAGE_TYPE:
        m = decode_image_cdr(payload)
        image = decode_raw_image(
            m.data,
            width=m.width,
            height=m.height,
            encoding=m.encoding,
            step=m.step,
            is_bigendian=m.is_bigendian,
        )
        return Ros2Image(topic, image, m.stamp_ns, m.frame_id, m.encoding, _attachment(sample))
    if type_name == COMPRESSED_IMAGE_TYPE:
        c = decode_compressed_image_cdr(payload)
        image = decode_compressed_image(c.data, c.format)[0]
        return Ros2Image(topic, image, c.stamp_ns, c.frame_id, c.format, _attachment(sample))
    raise Ros2ZenohError(f"{type_name} on {topic} is not an image type")


def frame_from_sample(sample: zenoh.Sample) -> tuple[bytes, str, WireAttachment]:
    """A ROS 2 image sample as a frame of the service: ``(payload, Zenoh encoding,
    attachment)``.

    The CDR payload is carried over unchanged (the service's frame decoder reads
    ``sensor_msgs`` images), its encoding named by the key's type; rmw_zenoh's attachment
    (sequence number, source timestamp) becomes the service's.

    Raises:
        Ros2ZenohError: the key is not an image topic's.
    """
    _, topic, type_name, _ = parse_topic_key(str(sample.key_expr))
    encodings = {IMAGE_TYPE: ROS_RAW_ENCODING, COMPRESSED_IMAGE_TYPE: ROS_COMPRESSED_ENCODING}
    if type_name not in encodings:
        raise Ros2ZenohError(f"{type_name} on {topic} is not an image type")
    att = _attachment(sample)
    wire = WireAttachment(max(att.sequence, 0), max(att.timestamp_ns, 0)) if att else None
    return sample.payload.to_bytes(), encodings[type_name], wire or WireAttachment()


# Node, publishers, subscriptions ----------------------------------------------------------


class Ros2Publisher:
    """A ROS 2 publisher on rmw_zenoh's wire (make it with :meth:`Ros2Node.create_publisher`)."""

    def __init__(self, node: Ros2Node, topic: str, type_name: str, qos: QoS) -> None:
        self.topic, self.type_name, self.qos = check_topic(topic), type_name, qos
        self.type_hash = type_hash(type_name)
        self.key = topic_key(node.domain_id, topic, type_name, self.type_hash)
        self.token_key = node.entity_key(next(_ids), "MP", topic, type_name, self.type_hash, qos)
        self.gid = hashlib.blake2b(self.token_key.encode(), digest_size=GID_SIZE).digest()
        self._sequence = itertools.count(1)
        self._lock = threading.Lock()
        session = node.session
        cdr = zenoh.Encoding.APPLICATION_CDR
        self._publisher = session.declare_publisher(self.key, encoding=cdr)
        self._token = session.liveliness().declare_token(self.token_key)

    def publish(self, payload: bytes, *, timestamp_ns: int | None = None) -> int:
        """Put one CDR-serialised message; returns its sequence number (1, 2, ...)."""
        with self._lock:
            seq = next(self._sequence)
        stamp = time.time_ns() if timestamp_ns is None else timestamp_ns
        self._publisher.put(payload, attachment=Attachment(seq, stamp, self.gid).encode())
        return seq

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Block until a subscriber on this topic is known (True) or ``timeout`` s pass."""
        if self._matching():
            return True
        changes: queue.Queue[bool] = queue.Queue()
        listener = self._publisher.declare_matching_listener(lambda st: changes.put(st.matching))
        try:
            deadline = time.monotonic() + timeout
            while not self._matching():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                try:
                    changes.get(timeout=left)
                except queue.Empty:
                    return False
            return True
        finally:
            listener.undeclare()

    def _matching(self) -> bool:
        status: Any = self._publisher.matching_status  # a MatchingStatus (stubs say bool)
        return bool(status.matching)

    def close(self) -> None:
        self._token.undeclare()
        self._publisher.undeclare()


class Ros2Subscription:
    """A ROS 2 subscription on rmw_zenoh's wire (:meth:`Ros2Node.create_subscription`).

    ``handler`` is what zenoh's ``declare_subscriber`` takes: a callback (called on a Zenoh
    thread: queue and return) or a handler such as ``zenoh.handlers.RingChannel(n)``, in
    which case :attr:`subscriber` is read with ``recv()`` / ``try_recv()``.
    """

    def __init__(self, node: Ros2Node, topic: str, type_name: str, handler: Any, qos: QoS) -> None:
        self.topic, self.type_name = check_topic(topic), type_name
        self.key = topic_key(node.domain_id, topic, type_name, "*")
        self.token_key = node.entity_key(
            next(_ids), "MS", topic, type_name, type_hash(type_name), qos
        )
        session = node.session
        self.subscriber = session.declare_subscriber(self.key, handler)
        self._token = session.liveliness().declare_token(self.token_key)

    def close(self) -> None:
        self._token.undeclare()
        self.subscriber.undeclare()


class Ros2Node:
    """A ROS 2 node that rmw_zenoh nodes and the ``ros2`` CLI see, on an open Zenoh session.

    Args:
        session: the Zenoh session (connected to the robot's rmw_zenoh router, or a peer).
        name: the node name (``[A-Za-z_][A-Za-z0-9_]*``).
        namespace, enclave: as in ROS 2 (``/``: none).
        domain_id: ``ROS_DOMAIN_ID``.

    Example:
        >>> with Ros2Node(session, "spherefast") as node:  # doctest: +SKIP
        ...     pub = node.create_publisher("/front/keypoints", "spherefast_msgs/msg/Keypoints")
        ...     pub.publish(encode_keypoints_cdr(msg))
    """

    def __init__(
        self,
        session: zenoh.Session,
        name: str = "spherefast",
        *,
        namespace: str = "/",
        enclave: str = "/",
        domain_id: int = 0,
    ) -> None:
        self.session, self.name = session, name
        self.namespace, self.enclave, self.domain_id = namespace, enclave, int(domain_id)
        self.zid = str(session.zid())
        self.node_id = next(_ids)
        self.token_key = liveliness_key(
            self.domain_id,
            self.zid,
            self.node_id,
            self.node_id,
            "NN",
            name,
            namespace=namespace,
            enclave=enclave,
        )
        self._entities: list[Ros2Publisher | Ros2Subscription] = []
        self._token = session.liveliness().declare_token(self.token_key)

    def entity_key(
        self, entity_id: int, kind: str, topic: str, type_name: str, hash_: str, qos: QoS
    ) -> str:
        """The liveliness token key of one of this node's publishers or subscriptions."""
        return liveliness_key(
            self.domain_id,
            self.zid,
            self.node_id,
            entity_id,
            kind,
            self.name,
            namespace=self.namespace,
            enclave=self.enclave,
            topic=topic,
            type_name=type_name,
            hash_=hash_,
            qos=qos,
        )

    def create_publisher(self, topic: str, type_name: str, qos: QoS | None = None) -> Ros2Publisher:
        """A publisher of ``type_name`` (a type committed in :mod:`spherefast_service.msgs`)."""
        pub = Ros2Publisher(self, topic, type_name, qos or QoS())
        self._entities.append(pub)
        return pub

    def create_subscription(
        self, topic: str, type_name: str, handler: Any, qos: QoS | None = None
    ) -> Ros2Subscription:
        """A subscription to ``topic`` (any type hash; see :class:`Ros2Subscription`)."""
        sub = Ros2Subscription(self, topic, type_name, handler, qos or QoS())
        self._entities.append(sub)
        return sub

    def create_image_subscription(
        self,
        topic: str,
        callback: Callable[[Ros2Image], None],
        *,
        compressed: bool | None = None,
        on_error: Callable[[str, Exception], None] | None = None,
    ) -> Ros2Subscription:
        """Subscribe to images, decoded for the detector, delivered to ``callback``.

        ``compressed=None`` picks ``CompressedImage`` for topics ending in
        ``/compressed`` (image_transport's naming), else ``Image``. ``callback`` runs on a
        Zenoh thread: hand the image to a queue and return. Samples that do not decode go
        to ``on_error(topic, exc)`` (default: dropped).
        """
        if compressed is None:
            compressed = topic.endswith("/compressed")
        type_name = COMPRESSED_IMAGE_TYPE if compressed else IMAGE_TYPE

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                image = image_from_sample(sample)
            except (CodecError, Ros2ZenohError) as exc:
                if on_error is not None:
                    on_error(topic, exc)
                return
            callback(image)

        return self.create_subscription(topic, type_name, on_sample)

    def close(self) -> None:
        """Undeclare every publisher, subscription and token (the ROS graph forgets them)."""
        for entity in reversed(self._entities):
            entity.close()
        self._entities.clear()
        self._token.undeclare()

    def __enter__(self) -> Ros2Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
