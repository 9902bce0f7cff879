"""ROS 2 estimator nodes: the shared :class:`~kf_estimator.nodes.base.EstimatorNode` and one console
script per estimator (see README.md here). ``scheduler``, ``params`` and ``diagnostics`` do not import rclpy."""
