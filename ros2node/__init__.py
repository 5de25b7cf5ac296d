"""carpe on a ROS 2 robot: camera topics in, decisions out, over DDS without a ROS installation."""
