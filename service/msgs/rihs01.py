"""ROS 2 type hashes (RIHS01) of the committed message definitions.

A ROS 2 type hash identifies a type by its fields, recursively; rmw_zenoh puts it in every
topic's key expression (``<domain>/<topic>/<type>/RIHS01_<hex>``), so a publisher and a
subscriber match only if their definitions agree. The algorithm (REP 2011, "Evolving
Message Types", and its implementation ``rosidl_generator_type_description``):

1. describe the type as a ``TypeDescription``: the type's own ``IndividualTypeDescription``
   (``type_name``, then ``fields``: ``name`` and ``type`` = ``type_id``, ``capacity``,
   ``string_capacity``, ``nested_type_name``) and those of every type it references,
   sorted by name; default values, constants and comments are left out;
2. serialise it as JSON with Python's defaults (``separators=(', ', ': ')``, ASCII, keys
   in that order);
3. ``RIHS01_`` + the SHA-256 of that text in lower-case hex.

``type_id`` is the ``type_description_interfaces/msg/FieldType`` constant: the value
type's id (int8 2 ... uint64 9, float 10, double 11, char 13, boolean 15, octet 16, string
17, wstring 18, bounded string 21, bounded wstring 22, nested 1), plus 48 for a fixed
array, 96 for a bounded and 144 for an unbounded sequence. A ``.msg`` ``byte`` is an IDL
``octet`` and a ``.msg`` ``char`` an IDL ``uint8``.

References:
    REP 2011 (ROS 2 type description and hashing); ``rosidl_generator_type_description``
    (``FIELD_TYPE_NAME_TO_ID``, ``serialize_field_type``, ``calculate_type_hash``); the
    published hashes it must reproduce are in tests/test_msgs.py.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from functools import cache
from typing import Any

from .msgdef import FieldType, MessageDefinition, dependencies, full_type_name, load

RIHS01_PREFIX = "RIHS01_"
#: .msg primitive -> FieldType id of its IDL type.
_TYPE_IDS = {
    "int8": 2,
    "uint8": 3,
    "int16": 4,
    "uint16": 5,
    "int32": 6,
    "uint32": 7,
    "int64": 8,
    "uint64": 9,
    "float32": 10,
    "float64": 11,
    "char": 3,
    "bool": 15,
    "byte": 16,
    "string": 17,
    "wstring": 18,
}
_BOUNDED_STRING_IDS = {"string": 21, "wstring": 22}
_NESTED_ID = 1
_KIND_OFFSET = {"": 0, "array": 48, "bounded": 96, "sequence": 144}


def _field_type(t: FieldType) -> dict[str, Any]:
    if t.nested:
        value_id = _NESTED_ID
    elif t.string_bound:
        value_id = _BOUNDED_STRING_IDS[t.base]
    else:
        value_id = _TYPE_IDS[t.base]
    return {
        "type_id": value_id + _KIND_OFFSET[t.kind],
        "capacity": t.size,
        "string_capacity": t.string_bound,
        "nested_type_name": t.base if t.nested else "",
    }


def _individual(definition: MessageDefinition) -> dict[str, Any]:
    return {
        "type_name": definition.type_name,
        "fields": [{"name": f.name, "type": _field_type(f.type)} for f in definition.fields],
    }


def type_description(
    type_name: str, lookup: Callable[[str], MessageDefinition] = load
) -> dict[str, Any]:
    """The hashed form of ``type_name``'s ``TypeDescription`` (no default values).

    Args:
        type_name: ``"pkg/msg/Type"``.
        lookup: type name -> definition (default: the committed definitions).

    Example:
        >>> desc = type_description("builtin_interfaces/msg/Time")["type_description"]
        >>> desc["fields"][0]["name"], desc["fields"][0]["type"]["type_id"]
        ('sec', 6)
    """
    full = full_type_name(type_name, "")
    refs = sorted(dependencies(full, lookup))
    return {
        "type_description": _individual(lookup(full)),
        "referenced_type_descriptions": [_individual(lookup(t)) for t in refs],
    }


def hash_description(description: dict[str, Any]) -> str:
    """``RIHS01_`` + the SHA-256 of a :func:`type_description`'s JSON text."""
    text = json.dumps(description, ensure_ascii=True, separators=(", ", ": "))
    return RIHS01_PREFIX + hashlib.sha256(text.encode("utf-8")).hexdigest()


@cache
def type_hash(type_name: str) -> str:
    """The RIHS01 type hash of ``type_name`` (``"pkg/msg/Type"``), as ROS 2 computes it.

    Raises:
        MsgDefinitionError: the type (or one it uses) is not committed here.

    Example:
        >>> type_hash("std_msgs/msg/Header")
        'RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01'
    """
    return hash_description(type_description(type_name))
