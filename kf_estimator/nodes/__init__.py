"""ROS 2 estimator nodes: :class:`~kf_estimator.nodes.base.EstimatorNode` wrapping one estimator, one
console script per estimator, and the node's parts (docs/nodes.md). ``scheduler``, ``params``,
``common_params``, ``params_file`` and ``diagnostics`` do not import rclpy."""
