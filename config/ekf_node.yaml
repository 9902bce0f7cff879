# ekf_node parameters: robot-arm demo (model identified from bags/robot_arm_estimation: torque -> motor speed, Ts 5 ms).
#   ros2 run kf_estimator ekf_node --ros-args --params-file config/ekf_node.yaml
# Every value shown is the built-in default: the node started without this file does the same.
# Marked (runtime): `ros2 param set` takes a new value while the node runs (checked, applied between
# steps, or refused with the reason); the others are read-only after start-up. `<node> --help` lists all.
/**:
  ros__parameters:
    model_file: config/models/robot_arm_demo.yaml    # absolute, or relative to the package share folder (runtime)
    inputs: ["/robot_arm/motor_torque:wrench.torque.z"]      # one channel per model input
    outputs: ["/robot_arm/joint_states:velocity[0]"]         # one channel per model output
    # prediction_period: 0.005    # s; default: the model's Ts (required for a continuous model)
    correction_every: 1           # (runtime) correct on every N-th prediction step (10: the seed's 10-step case)
    horizon: 0                    # (runtime) > 0: also publish y(k+horizon|k) on ~/forecast/<output>
    reorder_window: 0.05          # s that messages wait to be put in stamp order
    sensor_timeout: 0.5           # (runtime) s without a measurement before diagnostics report a timeout
    time_jump_threshold: 1.0      # s; a larger stamp jump (looping bag) resets the estimator
    flush_timeout: 0.5            # s of silence after which the reorder buffer is processed
    # Q: [..]  R: [..]  x0: [..]  P0: [..]   # noise / initial-state overrides (diagonal or row-major full; Q, R runtime)
    qos: sensor_data              # or reliable (with bag_player --rate 0: lossless)
    qos_depth: 100                # history depth of subscriptions and publishers (0: keep all)
    frame_id: ""                  # (runtime) empty: the measurement's frame_id
    managed: false                # true: a lifecycle node, unconfigured until `ros2 lifecycle set <node> configure`
    mode: data                    # data: advance by header stamps; timer: by the node clock
    diagnostics_period: 1.0       # (runtime) s between /diagnostics messages
    mahalanobis_gate: 0.0        # (runtime) > 0: skip a measured entry with e^2/S above it (25 = 5 sigma); 0: off
    # ekf_node has no parameters of its own (the linear model's matrices are its Jacobians)
