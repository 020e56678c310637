# spherefast_msgs/msg/Keypoints
# The corners that spherefast (FAST corner detection on the sphere) found in one image.
#
# Interface version 1.1 (1.0 ended at total_s). Version rules (docs/wire-format.md#versions): fields are never
# renamed, retyped, reordered or removed; a later version may only append fields, and it
# changes the type hash (RIHS01), so its topics are a new key expression on rmw_zenoh.
#
# Pixels: x = column, y = row, with the centre of the top-left pixel at (0, 0) (OpenCV's
# convention; foxglove_msgs/ImageAnnotations count from the pixel's corner: add 0.5).
# Bearings: unit vectors in the camera's optical frame (x right, y down, z forward).

# The image's header, echoed: stamp is the image's time, frame_id its optical frame.
std_msgs/Header header

# Image size in pixels (rows, columns).
uint32 height
uint32 width

# The sender's frame counter, echoed (0 when the image came without one).
uint64 sequence

# True if the detector found more corners than its max_keypoints setting and kept only
# the strongest.
bool truncated

# N corners: positions[2i], positions[2i+1] are corner i's x and y in pixels;
# bearings[3i..3i+2] its unit bearing vector; scores[i] its FAST score (higher is stronger).
float32[] positions
float32[] bearings
float32[] scores

# The detector settings used for this image: a JSON object with sorted keys (ring,
# threshold, n, ...; see docs/service.md).
string settings

# Service-side durations in seconds, 0 when not measured: waiting in the queue, decoding
# the image, detecting, and from receipt to encoding this message.
float32 queue_s
float32 decode_s
float32 detect_s
float32 total_s

# Version 1.1: local features, for detectors that compute them; each array is empty when
# not computed. scales[i]: corner i's scale (pyramid scale factor, 1 = full resolution);
# angles[i]: its orientation in radians; descriptors: N x D bytes, corner i's descriptor
# at [D*i, D*i+D) (D = 32 for ORB/BRIEF: D = len(descriptors) / N); descriptor: the
# descriptor type's name ("orb", ...), "" for none.
float32[] scales
float32[] angles
uint8[] descriptors
string descriptor
