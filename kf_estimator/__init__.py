"""kf_estimator: identified models -> online state and output estimators for ROS 2.

Pipeline (one sub-package per stage; only ``nodes`` and ``tools`` import rclpy):

    data -> identification -> model (the YAML model file) -> estimators -> nodes
"""

__version__ = "0.1.0"
