"""The service's Zenoh key expressions, in one place and free of heavy imports.

``spherefast/<camera>/<leaf>`` with leaf ``image`` (frames in), ``keypoints`` (results
out), ``detect`` and ``info`` (queryables); ``spherefast/service/<instance>`` is each
instance's liveliness token. The client, ``replay`` and the node all build keys here, so
that importing the client does not load Warp or the detector.
"""

from __future__ import annotations

PREFIX = "spherefast"
LIVELINESS_PREFIX = f"{PREFIX}/service"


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
