"""ROS 2 ``.msg`` definitions committed in this package: parsed fields and MCAP schema text.

The definitions live in ``service/msgs/ros2/<package>/msg/<Type>.msg``: spherefast's own
``spherefast_msgs/msg/Keypoints`` and, with their fields exactly as upstream, the standard
types it and the service use (``std_msgs/Header``, ``builtin_interfaces/Time``,
``sensor_msgs/Image`` and ``CompressedImage``, Foxglove's ``foxglove_msgs/ImageAnnotations``
and its parts). One parsed definition feeds the MCAP ``ros2msg`` schemas
(:func:`ros2msg_schema`), the type hashes (:mod:`.rihs01`) and the CDR codecs' tests.

The ``.msg`` grammar handled is the ROS 2 one (design.ros2.org "Interface definition"):
``TYPE NAME [DEFAULT]`` fields and ``TYPE NAME=VALUE`` constants, ``#`` comments, the
primitive types, ``string<=N``, arrays ``T[N]``, bounded ``T[<=N]`` and unbounded ``T[]``
sequences, and nested types as ``pkg/Type`` (or ``Type`` for one of the same package).

References:
    MCAP format registry, schema encoding ``ros2msg``: "the .msg definition is stored
    alongside its dependencies": the top-level text first, then each dependency after a
    line of 80 ``=`` and a line ``MSG: <package>/<Type>`` (mcap.dev/spec/registry).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from importlib import resources

#: The primitive types of ROS 2 ``.msg`` files.
PRIMITIVES = frozenset(
    {
        "bool",
        "byte",
        "char",
        "float32",
        "float64",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "string",
        "wstring",
    }
)
_TYPE = re.compile(
    r"^(?P<base>[A-Za-z][A-Za-z0-9_/]*)(?:<=(?P<sbound>\d+))?"
    r"(?:\[(?P<bounded><=)?(?P<size>\d*)\])?$"
)
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
_CONSTANT = re.compile(r"^\s*\S+\s+[A-Z][A-Z0-9_]*\s*=")
SEPARATOR = "=" * 80


class MsgDefinitionError(ValueError):
    """A ``.msg`` definition that cannot be parsed, or a type that is not committed here."""


@dataclass(frozen=True)
class FieldType:
    """The type of one field.

    Attributes:
        base: a primitive name (``"float32"``, ``"string"``, ...) or, for a nested type,
            its full name ``"pkg/msg/Type"``.
        nested: True for a nested message type.
        kind: ``""`` (a single value), ``"array"`` (fixed size), ``"bounded"`` or
            ``"sequence"`` (unbounded).
        size: the array size or sequence bound (0 for unbounded sequences and scalars).
        string_bound: N of ``string<=N`` (0: unbounded).
    """

    base: str
    nested: bool = False
    kind: str = ""
    size: int = 0
    string_bound: int = 0


@dataclass(frozen=True)
class Field:
    """One field of a message: its name and :class:`FieldType`."""

    name: str
    type: FieldType


@dataclass(frozen=True)
class MessageDefinition:
    """A parsed ``.msg`` file.

    Attributes:
        type_name: ``"pkg/msg/Type"``.
        text: the file's text as committed (what schemas and type sources carry).
        fields: the fields in order (constants and comments are not fields).
    """

    type_name: str
    text: str
    fields: tuple[Field, ...]

    @property
    def nested_types(self) -> tuple[str, ...]:
        """Full names of the nested types its fields use, in field order, once each."""
        return tuple(dict.fromkeys(f.type.base for f in self.fields if f.type.nested))


def full_type_name(name: str, package: str) -> str:
    """``pkg/Type`` or ``Type`` (of ``package``) or ``pkg/msg/Type`` -> ``pkg/msg/Type``.

    Example:
        >>> full_type_name("std_msgs/Header", "spherefast_msgs")
        'std_msgs/msg/Header'
        >>> full_type_name("Point2", "foxglove_msgs")
        'foxglove_msgs/msg/Point2'
    """
    parts = name.split("/")
    if len(parts) == 1:
        return f"{package}/msg/{name}"
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3 and parts[1] == "msg":
        return name
    raise MsgDefinitionError(f"bad type name {name!r}")


def parse_field_type(token: str, package: str) -> FieldType:
    """Parse a field's type token (``float32[]``, ``string<=8``, ``pkg/Type[<=4]``, ...).

    Raises:
        MsgDefinitionError: a token that is not a ROS 2 field type.
    """
    m = _TYPE.match(token)
    if m is None:
        raise MsgDefinitionError(f"bad field type {token!r}")
    base, sbound, size = m["base"], m["sbound"], m["size"]
    nested = base not in PRIMITIVES
    if sbound is not None and base not in ("string", "wstring"):
        raise MsgDefinitionError(f"only strings take a bound, not {token!r}")
    if m.group(0).endswith("]"):
        kind = "bounded" if m["bounded"] else "array" if size else "sequence"
        if m["bounded"] and not size:
            raise MsgDefinitionError(f"bounded sequence without a bound in {token!r}")
    else:
        kind = ""
    return FieldType(
        full_type_name(base, package) if nested else base,
        nested,
        kind,
        int(size or 0),
        int(sbound or 0),
    )


def parse_msg(type_name: str, text: str) -> MessageDefinition:
    """Parse the text of the ``.msg`` file of ``type_name`` (``"pkg/msg/Type"``).

    Raises:
        MsgDefinitionError: a line that is neither a field, a constant nor a comment.

    Example:
        >>> d = parse_msg("a/msg/B", "# c\\nfloat32[] xs  # xs\\nuint8 K=1\\nstring s 'x'\\n")
        >>> [(f.name, f.type.base, f.type.kind) for f in d.fields]
        [('xs', 'float32', 'sequence'), ('s', 'string', '')]
    """
    package = type_name.split("/")[0]
    fields = []
    for number, raw in enumerate(text.splitlines(), 1):
        if _CONSTANT.match(raw):  # a string constant's value may hold a '#'
            continue
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 2)
        if len(parts) < 2 or not _NAME.match(parts[1]):
            raise MsgDefinitionError(f"{type_name} line {number}: cannot parse {raw.strip()!r}")
        fields.append(Field(parts[1], parse_field_type(parts[0], package)))
    return MessageDefinition(type_name, text, tuple(fields))


@cache
def load(type_name: str) -> MessageDefinition:
    """The committed definition of ``type_name`` (``"pkg/msg/Type"`` or ``"pkg/Type"``).

    Raises:
        MsgDefinitionError: no such definition is committed here.

    Example:
        >>> [f.name for f in load("std_msgs/msg/Header").fields]
        ['stamp', 'frame_id']
    """
    full = full_type_name(type_name, "")
    package, _, name = full.split("/")
    path = resources.files(__package__) / "ros2" / package / "msg" / f"{name}.msg"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MsgDefinitionError(f"no definition of {full} in spherefast_service.msgs") from None
    return parse_msg(full, text)


def dependencies(
    type_name: str, lookup: Callable[[str], MessageDefinition] | None = None
) -> list[str]:
    """Every type ``type_name`` uses, directly or not, in depth-first field order.

    Args:
        type_name: ``"pkg/msg/Type"``.
        lookup: type name -> definition (default: :func:`load`, the committed ones).

    Example:
        >>> dependencies("sensor_msgs/msg/Image")
        ['std_msgs/msg/Header', 'builtin_interfaces/msg/Time']
    """
    find = lookup or load
    seen: dict[str, None] = {}

    def visit(name: str) -> None:
        for dep in find(name).nested_types:
            if dep not in seen:
                seen[dep] = None
                visit(dep)

    visit(full_type_name(type_name, ""))
    return list(seen)


def ros2msg_schema(type_name: str) -> str:
    """The MCAP ``ros2msg`` schema data of ``type_name``: its text, then each dependency's.

    Example:
        >>> print(ros2msg_schema("std_msgs/msg/Header").split(SEPARATOR)[1].strip())
        MSG: builtin_interfaces/Time
        # builtin_interfaces/msg/Time (ROS 2 rcl_interfaces), fields only.
        <BLANKLINE>
        int32 sec
        uint32 nanosec
    """
    parts = [load(type_name).text.rstrip("\n") + "\n"]
    for dep in dependencies(type_name):
        package, _, name = dep.split("/")
        parts.append(f"{SEPARATOR}\nMSG: {package}/{name}\n{load(dep).text.rstrip()}\n")
    return "".join(parts)


def dds_type_name(type_name: str) -> str:
    """The DDS name of a ROS 2 message type, as rmw_zenoh puts it in key expressions.

    Example:
        >>> dds_type_name("sensor_msgs/msg/Image")
        'sensor_msgs::msg::dds_::Image_'
    """
    package, kind, name = full_type_name(type_name, "").split("/")
    return f"{package}::{kind}::dds_::{name}_"
