# armax_rls_node: recursive ARMAX (RELS with forgetting) feeding a time-varying Kalman filter
# (seed 000, "Linear Time-Varying Models"). Runs on the robot-arm demo topics without a model file.
#   ros2 run kf_estimator armax_rls_node --ros-args --params-file config/armax_rls_node.yaml
# Every value shown is the built-in default: the node started without this file does the same
# (the common parameters not shown keep their defaults, as in config/kalman_node.yaml).
# Robot-arm demo validation record (1-step prediction fit, from theta = 0): [2 2 1 1] with
# lambda = 0.995 -> 96.3 %, lambda = 1 -> 97.2 % (test/test_armax_rls.py).
armax_rls_node:
  ros__parameters:
    model_file: ""                      # none: start from initial_parameters (or zeros); (runtime) a model file
    prediction_period: 0.005            # s, the ARMAX sample time (the arm's 200 Hz controller; built in only
                                        # without a model file: a model runs at its Ts)
    inputs: ["/robot_arm/motor_torque:wrench.torque.z"]
    outputs: ["/robot_arm/joint_states:velocity[0]"]
    orders: [2, 2, 1, 1]                # [na, nb, nc, nk]: A(q) y = B(q) u + C(q) e, B = b1 q^-nk + ...
                                        # (built in only without a model file; a model's polynomial gives its own)
    forgetting_factor: 0.995            # lambda in (0, 1]; memory about 1 / (1 - lambda) = 200 samples (1 s)
    initial_covariance: [10000.0]       # P(0) = 1e4 I (MATLAB's default)
    variance_window: 200                # samples in ~/output_error_variance (1 s)
