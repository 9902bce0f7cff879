rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    description: 'seed 000 robot arm, validation: 0.1/0.3/0.5 Hz multisine, peak 40
      rad/s'
    generator: kf_estimator.demo.make_bags
    seed: '1'
  duration:
    nanoseconds: 9995000000
  files:
  - duration:
      nanoseconds: 9995000000
    message_count: 4000
    path: robot_arm_validation.db3
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 4000
  relative_file_paths:
  - robot_arm_validation.db3
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 2000
    topic_metadata:
      name: /robot_arm/motor_torque
      offered_qos_profiles: "- avoid_ros_namespace_conventions: false\n  deadline:
        {nsec: 0, sec: 0}\n  depth: 10\n  durability: 2\n  history: 1\n  lifespan:
        {nsec: 0, sec: 0}\n  liveliness: 1\n  liveliness_lease_duration: {nsec: 0,
        sec: 0}\n  reliability: 1"
      serialization_format: cdr
      type: geometry_msgs/msg/WrenchStamped
      type_description_hash: 
        RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77
  - message_count: 2000
    topic_metadata:
      name: /robot_arm/joint_states
      offered_qos_profiles: "- avoid_ros_namespace_conventions: false\n  deadline:
        {nsec: 0, sec: 0}\n  depth: 10\n  durability: 2\n  history: 1\n  lifespan:
        {nsec: 0, sec: 0}\n  liveliness: 1\n  liveliness_lease_duration: {nsec: 0,
        sec: 0}\n  reliability: 1"
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  version: 8
