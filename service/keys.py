"""The service's Zenoh key expressions and camera ids, in one place and free of heavy imports.

Version 1 of the wire lives under ``spherefast/v1`` (a later, incompatible version is
served beside it under ``spherefast/v2``):

* ``spherefast/v1/<camera>/<leaf>``, leaf :data:`LEAVES`: ``image`` (frames in),
  ``keypoints`` and ``annotations`` (results out), ``detect`` and ``info`` (queryables);
* ``spherefast/v1/<camera>/instance/<instance>/<leaf>`` (:func:`instance_key`): the same
  ``detect`` and ``info`` of one instance (replica) of the camera;
* liveliness tokens ``spherefast/v1/service/<instance>`` for each instance, and
  ``spherefast/v1/<camera>/service/<instance>`` for each camera an instance serves (under
  the camera's own prefix, so an access-control rule on ``spherefast/v1/<camera>/**``
  scopes everything about one camera).

The client, ``replay``, the configuration and the node all build keys and check camera
ids here, so that importing the client does not load Warp or the detector.
"""

from __future__ import annotations

import re

#: The wire's major version, the second chunk of every key.
VERSION = "v1"
PREFIX = f"spherefast/{VERSION}"
LIVELINESS_PREFIX = f"{PREFIX}/service"
#: The leaves under a camera's key.
LEAVES = ("image", "keypoints", "annotations", "detect", "info")
#: The chunk between a camera and an instance name in instance-addressed keys.
INSTANCE_CHUNK = "instance"

#: A camera id (and an instance name): one Zenoh key chunk, no wildcard or reserved
#: character, so that ``spherefast/v1/<camera>/detect`` names exactly one camera.
CAMERA_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


def key(camera: str, leaf: str) -> str:
    """``spherefast/v1/<camera>/<leaf>``.

    Example:
        >>> key("front", "detect")
        'spherefast/v1/front/detect'
    """
    return f"{PREFIX}/{camera}/{leaf}"


def instance_key(camera: str, leaf: str, instance: str) -> str:
    """The key of ``leaf`` (``detect``, ``info``) of one instance serving ``camera``.

    Example:
        >>> instance_key("front", "detect", "gpu0")
        'spherefast/v1/front/instance/gpu0/detect'
    """
    return f"{PREFIX}/{camera}/{INSTANCE_CHUNK}/{instance}/{leaf}"


def parse_key(key_expr: str) -> tuple[str, str | None, str] | None:
    """``(camera, instance or None, leaf)`` of a camera key or an instance key; None for
    anything else (another version, a wildcard-free key of another shape).

    Example:
        >>> parse_key("spherefast/v1/front/instance/gpu0/detect")
        ('front', 'gpu0', 'detect')
    """
    parts = str(key_expr).split("/")
    if parts[:2] != PREFIX.split("/"):
        return None
    if len(parts) == 4:
        return parts[2], None, parts[3]
    if len(parts) == 6 and parts[3] == INSTANCE_CHUNK:
        return parts[2], parts[4], parts[5]
    return None


def liveliness_key(instance: str) -> str:
    """The liveliness token of service instance ``instance`` (``"*"``: every instance)."""
    return f"{LIVELINESS_PREFIX}/{instance}"


def camera_liveliness_key(camera: str, instance: str) -> str:
    """The token by which ``instance`` announces that it serves ``camera`` (``"*"`` for
    either: every camera, every instance).

    Example:
        >>> camera_liveliness_key("front", "gpu0")
        'spherefast/v1/front/service/gpu0'
    """
    return f"{PREFIX}/{camera}/service/{instance}"


def parse_camera_liveliness(key_expr: str) -> tuple[str, str] | None:
    """``(camera, instance)`` of a camera token, or None if ``key_expr`` is not one.

    Example:
        >>> parse_camera_liveliness("spherefast/v1/front/service/gpu0")
        ('front', 'gpu0')
    """
    parts = str(key_expr).split("/")
    if len(parts) == 5 and parts[:2] == PREFIX.split("/") and parts[3] == "service":
        return parts[2], parts[4]
    return None


def camera_id_problem(name: object) -> str | None:
    """Why ``name`` is not a camera id (a phrase), or None if it is one.

    Example:
        >>> camera_id_problem("rig/left")
        "contains '/': a camera id is one key chunk (spherefast/v1/<camera>/detect)"
    """
    if not isinstance(name, str):
        return f"must be a string, got {type(name).__name__}"
    if not name:
        return "is empty"
    if "/" in name:
        return f"contains '/': a camera id is one key chunk ({PREFIX}/<camera>/detect)"
    if any(c in name for c in "*$?#"):
        return "contains a wildcard or reserved character (* $ ? #)"
    if not CAMERA_ID.match(name):
        return f"must match {CAMERA_ID.pattern} (letters, digits, _ . -; at most 64)"
    return None
