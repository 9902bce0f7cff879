"""ROS 2 command-line tools: ``bag_player`` and ``bag_recorder`` (rosbags-based ros2 bag play / record)."""
