"""Committed message definitions: parsing, ros2msg schemas, RIHS01 type hashes, the .proto.

The type hashes are checked against values ROS 2 itself published: the hashes that
``rosidl_generator_c`` compiled into ``sensor_msgs/msg/detail/image__description.c``
(Jazzy; it lists Image's own hash and those of ``std_msgs/msg/Header`` and
``builtin_interfaces/msg/Time``) and the ``std_msgs/msg/String`` hash printed in
rmw_zenoh's docs/design.md key-expression examples; the types ROS does not ship (ours,
Foxglove's) against rosbags' independent implementation (``Typestore.hash_rihs01``).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from spherefast_service.msgs import (
    ANNOTATIONS_TYPE,
    KEYPOINTS_TYPE,
    MsgDefinitionError,
    dds_type_name,
    dependencies,
    load,
    ros2msg_schema,
    type_hash,
)
from spherefast_service.msgs.keypoints_pb2 import Keypoints as KeypointsProto
from spherefast_service.msgs.msgdef import SEPARATOR, parse_field_type, parse_msg
from spherefast_service.msgs.rihs01 import _field_type, hash_description, type_description

REPO = Path(__file__).resolve().parents[1]

# From rosidl_generator_c's generated image__description.c (ROS 2 Jazzy sensor_msgs).
PUBLISHED = {
    "sensor_msgs/msg/Image": "d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "std_msgs/msg/Header": "f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "builtin_interfaces/msg/Time": (
        "b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197"
    ),
}
# rmw_zenoh docs/design.md: 0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74...
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


@pytest.mark.parametrize("type_name", sorted(PUBLISHED))
def test_type_hash_matches_the_published_value(type_name: str) -> None:
    assert type_hash(type_name) == "RIHS01_" + PUBLISHED[type_name]


def test_type_hash_of_a_definition_given_as_text() -> None:
    """std_msgs/msg/String is not committed: hash it from its one-line definition."""
    string = parse_msg("std_msgs/msg/String", "string data\n")
    desc = type_description("std_msgs/msg/String", lambda name: string)
    assert hash_description(desc) == STRING_HASH


def _rosbags_store():
    store = get_typestore(Stores.ROS2_JAZZY)
    for top in (KEYPOINTS_TYPE, ANNOTATIONS_TYPE):
        for name in (top, *dependencies(top)):
            if name not in store.types:
                store.register(get_types_from_msg(load(name).text, name))
    return store


@pytest.mark.parametrize(
    "type_name", [KEYPOINTS_TYPE, ANNOTATIONS_TYPE, "sensor_msgs/msg/CompressedImage"]
)
def test_type_hash_matches_rosbags(type_name: str) -> None:
    assert type_hash(type_name) == _rosbags_store().hash_rihs01(type_name)


def test_type_description_lists_references_sorted_without_defaults() -> None:
    desc = type_description(KEYPOINTS_TYPE)
    assert [t["type_name"] for t in desc["referenced_type_descriptions"]] == [
        "builtin_interfaces/msg/Time",
        "std_msgs/msg/Header",
    ]
    fields = {f["name"]: f["type"] for f in desc["type_description"]["fields"]}
    assert fields["positions"] == {
        "type_id": 154,
        "capacity": 0,
        "string_capacity": 0,
        "nested_type_name": "",
    }  # float32 unbounded sequence
    assert fields["header"]["type_id"] == 1
    assert fields["header"]["nested_type_name"] == "std_msgs/msg/Header"
    assert fields["truncated"]["type_id"] == 15


@pytest.mark.parametrize(
    ("token", "want"),
    [
        ("float64[9]", ("float64", "array", 9, 0)),
        ("int32[<=5]", ("int32", "bounded", 5, 0)),
        ("string<=8", ("string", "", 0, 8)),
        ("string<=8[]", ("string", "sequence", 0, 8)),
        ("Point2[]", ("foxglove_msgs/msg/Point2", "sequence", 0, 0)),
    ],
)
def test_field_types(token: str, want: tuple) -> None:
    t = parse_field_type(token, "foxglove_msgs")
    assert (t.base, t.kind, t.size, t.string_bound) == want


def test_bounded_kinds_give_their_type_ids() -> None:
    d = parse_msg("a/msg/B", "float64[9] m\nint32[<=5] b\nstring<=8 s\nwstring w\nbyte o\nchar c\n")
    got = [
        (
            _field_type(f.type)["type_id"],
            _field_type(f.type)["capacity"],
            _field_type(f.type)["string_capacity"],
        )
        for f in d.fields
    ]
    # float64 array 11+48, int32 bounded seq 6+96, bounded string 21, wstring 18,
    # byte = octet 16, char = uint8 3 (rosidl's .msg -> .idl mapping)
    assert got == [(59, 9, 0), (102, 5, 0), (21, 0, 8), (18, 0, 0), (16, 0, 0), (3, 0, 0)]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("float32", "cannot parse"),
        ("float32 Bad", "cannot parse"),
        ("uint8<=3 x", "only strings take a bound"),
        ("uint8[<=] x", "without a bound"),
        ("uint8[x] y", "bad field type"),
        ("a/b/c/d x", "bad type name"),
    ],
)
def test_bad_definitions_are_refused(text: str, match: str) -> None:
    with pytest.raises(MsgDefinitionError, match=match):
        parse_msg("p/msg/T", text)


def test_unknown_type_is_refused() -> None:
    with pytest.raises(MsgDefinitionError, match="no definition of geometry_msgs/msg/Point"):
        load("geometry_msgs/Point")


def test_ros2msg_schema_concatenates_dependencies() -> None:
    text = ros2msg_schema(ANNOTATIONS_TYPE)
    blocks = text.split(SEPARATOR + "\n")
    assert blocks[0] == load(ANNOTATIONS_TYPE).text
    names = [b.splitlines()[0] for b in blocks[1:]]
    assert sorted(names) == sorted(
        f"MSG: {d.replace('/msg/', '/')}" for d in dependencies(ANNOTATIONS_TYPE)
    )
    assert "MSG: foxglove_msgs/Point2" in names and "MSG: builtin_interfaces/Time" in names
    assert dds_type_name(KEYPOINTS_TYPE) == "spherefast_msgs::msg::dds_::Keypoints_"


def test_proto_descriptor_matches_the_committed_proto() -> None:
    """Every field line of the .proto (label, type, name, number) is in the generated module."""
    text = (REPO / "service/msgs/proto/spherefast/v1/keypoints.proto").read_text()
    declared = re.findall(r"^\s*(repeated\s+)?([\w.]+)\s+(\w+)\s*=\s*(\d+);", text, re.M)
    scalar = {"float": 2, "uint32": 13, "uint64": 4, "bool": 8, "string": 9, "bytes": 12}
    fields = KeypointsProto.DESCRIPTOR.fields_by_name
    assert sorted(n for *_, n, _ in declared) == sorted(fields)
    for repeated, typ, name, number in declared:
        f = fields[name]
        assert f.number == int(number)
        assert f.is_repeated == bool(repeated)  # type: ignore[attr-defined]
        if typ in scalar:
            assert f.type == scalar[typ], name
        else:
            assert f.message_type.full_name == typ.removeprefix(".")
    assert KeypointsProto.DESCRIPTOR.full_name == "spherefast.v1.Keypoints"


def test_generated_module_is_current() -> None:
    """tools/generate_proto.py --check: protoc on the committed .proto gives the same module."""
    pytest.importorskip("grpc_tools", reason="grpcio-tools (protoc) is a development tool")
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "tools/generate_proto.py", "--check"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
