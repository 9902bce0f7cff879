format: kf_estimator/model/v1
name: seed000_greybox
domain: continuous
inputs:
- name: torque
  unit: N m
outputs:
- name: motor_speed
  unit: rad/s
A:
- [0.0, 0.0, 1.0, -1.0, 0.0]
- [0.0, 0.0, 0.0, 1.0, -1.0]
- [-2102.0, 0.0, -7.171, 9.767, 0.0]
- [721.2, -411.5, 0.05869, -2.068, 0.0008415]
- [0.0, 3886.0, 0.0, 17.25, -17.25]
B:
- [0.0]
- [0.0]
- [120.7]
- [0.0]
- [0.0]
C:
- [0.0, 0.0, 1.0, 0.0, 0.0]
D:
- [0.0]
K:
- [-1.263]
- [-0.1483]
- [65.71]
- [-2.804]
- [4.162]
noise_variance:
- [1.0]
Q:
- [3.96, 0.0, 0.0, 0.0, 0.0]
- [0.0, 0.1688, 0.0, 0.0, 0.0]
- [0.0, 0.0, 5.82, 0.0, 0.0]
- [0.0, 0.0, 0.0, 290.8, 0.0]
- [0.0, 0.0, 0.0, 0.0, 8755.0]
R:
- [1.0]
x0: [0.0, 0.0, 0.0, 0.0, 0.0]
parameters:
- name: k31
  value: 2102
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: k33
  value: 7.171
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: k34
  value: 9.767
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: b
  value: 120.7
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: k41
  value: 721.2
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: k42
  value: 411.5
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: k43
  value: 0.05869
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: k44
  value: 2.068
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: k45
  value: 0.0008415
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: k52
  value: 3886
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: k5
  value: 17.25
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: rw1
  value: 3.96
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: rw2
  value: 0.1688
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: rw3
  value: 5.82
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: rw4
  value: 290.8
  std: null
  min: 0.0
  max: .inf
  fixed: false
- name: rw5
  value: 8755
  std: null
  min: 0.0
  max: .inf
  fixed: false
provenance:
  method: printed in seed 000 (MATLAB greyest, robotARMLinearODE)
  source: shared/seeds/000
  fit_estimation_percent: 86.94
  FPE: 7.523
  MSE: 7.403
  note: Rw = diag(r), Ry = 1 as in the ODE file; K is the printed gain
