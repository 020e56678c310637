# std_msgs/msg/Header (ROS 2 common_interfaces), fields only: the type hash (RIHS01) and
# the CDR layout depend on the fields, not on comments.

builtin_interfaces/Time stamp
string frame_id
