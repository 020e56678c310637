"""The service's Zenoh key expressions and camera ids, in one place and free of heavy imports.

``spherefast/<camera>/<leaf>`` with leaf ``image`` (frames in), ``keypoints`` (results
out), ``detect`` and ``info`` (queryables). Liveliness tokens: ``spherefast/service/<instance>``
for each instance, and ``spherefast/<camera>/service/<instance>`` for each camera an
instance serves (under the camera's own prefix, so an access-control rule on
``spherefast/<camera>/**`` scopes everything about one camera). The client, ``replay``,
the configuration and the node all build keys and check camera ids here, so that
importing the client does not load Warp or the detector.
"""

from __future__ import annotations

import re

PREFIX = "spherefast"
LIVELINESS_PREFIX = f"{PREFIX}/service"

#: A camera id (and an instance name): one Zenoh key chunk, no wildcard or reserved
#: character, so that ``spherefast/<camera>/detect`` names exactly one camera.
CAMERA_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


def key(camera: str, leaf: str) -> str:
    """``spherefast/<camera>/<leaf>``.

    Example:
        >>> key("front", "detect")
        'spherefast/front/detect'
    """
    return f"{PREFIX}/{camera}/{leaf}"


def liveliness_key(instance: str) -> str:
    """The liveliness token of service instance ``instance`` (``"*"``: every instance)."""
    return f"{LIVELINESS_PREFIX}/{instance}"


def camera_liveliness_key(camera: str, instance: str) -> str:
    """The token by which ``instance`` announces that it serves ``camera`` (``"*"`` for
    either: every camera, every instance).

    Example:
        >>> camera_liveliness_key("front", "gpu0")
        'spherefast/front/service/gpu0'
    """
    return f"{PREFIX}/{camera}/service/{instance}"


def parse_camera_liveliness(key_expr: str) -> tuple[str, str] | None:
    """``(camera, instance)`` of a camera token, or None if ``key_expr`` is not one."""
    parts = str(key_expr).split("/")
    if len(parts) == 4 and parts[0] == PREFIX and parts[2] == "service":
        return parts[1], parts[3]
    return None


def camera_id_problem(name: object) -> str | None:
    """Why ``name`` is not a camera id (a phrase), or None if it is one.

    Example:
        >>> camera_id_problem("rig/left")
        "contains '/': a camera id is one key chunk (spherefast/<camera>/detect)"
    """
    if not isinstance(name, str):
        return f"must be a string, got {type(name).__name__}"
    if not name:
        return "is empty"
    if "/" in name:
        return "contains '/': a camera id is one key chunk (spherefast/<camera>/detect)"
    if any(c in name for c in "*$?#"):
        return "contains a wildcard or reserved character (* $ ? #)"
    if not CAMERA_ID.match(name):
        return f"must match {CAMERA_ID.pattern} (letters, digits, _ . -; at most 64)"
    return None
