"""Message definitions: committed ROS 2 ``.msg`` files, the ``.proto``, and what they give.

spherefast publishes and records two messages, each in a ROS 2 and a protobuf form:

* keypoints: ``spherefast_msgs/msg/Keypoints`` (``ros2/spherefast_msgs/msg/Keypoints.msg``,
  CDR) and ``spherefast.v1.Keypoints`` (``proto/spherefast/v1/keypoints.proto``; the Python
  module :mod:`.keypoints_pb2` is generated from it by ``tools/generate_proto.py``);
* the overlay: Foxglove's ``foxglove_msgs/msg/ImageAnnotations`` (CDR) and
  ``foxglove.ImageAnnotations`` (protobuf, from ``foxglove-schemas-protobuf``).

The field-by-field reference and the version rules are in docs/wire-format.md.

Example:
    >>> from spherefast_service.msgs import KEYPOINTS_TYPE, type_hash
    >>> type_hash(KEYPOINTS_TYPE).startswith("RIHS01_")
    True
"""

from .msgdef import (
    MessageDefinition,
    MsgDefinitionError,
    dds_type_name,
    dependencies,
    load,
    ros2msg_schema,
)
from .rihs01 import type_hash

#: ROS 2 type of the keypoints messages.
KEYPOINTS_TYPE = "spherefast_msgs/msg/Keypoints"
#: ROS 2 type of the overlay (Foxglove's image annotations).
ANNOTATIONS_TYPE = "foxglove_msgs/msg/ImageAnnotations"
#: ROS 2 image types.
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
#: Protobuf full names of the keypoints and of the overlay.
KEYPOINTS_PROTO = "spherefast.v1.Keypoints"
ANNOTATIONS_PROTO = "foxglove.ImageAnnotations"

__all__ = [
    "ANNOTATIONS_PROTO",
    "ANNOTATIONS_TYPE",
    "COMPRESSED_IMAGE_TYPE",
    "IMAGE_TYPE",
    "KEYPOINTS_PROTO",
    "KEYPOINTS_TYPE",
    "MessageDefinition",
    "MsgDefinitionError",
    "dds_type_name",
    "dependencies",
    "load",
    "ros2msg_schema",
    "type_hash",
]
