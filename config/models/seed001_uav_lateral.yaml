format: kf_estimator/model/v1
name: seed001_uav_lateral
domain: discrete
Ts: 0.01
inputs:
- name: setpoint_y
  unit: m
outputs:
- name: position_y
  unit: m
- name: acceleration_y
  unit: m/s^2
A:
- [3.8599, -2.7947, 1.7995, -0.8695]
- [2.0, 0.0, 0.0, 0.0]
- [0.0, 1.0, 0.0, 0.0]
- [0.0, 0.0, 0.5, 0.0]
B:
- [0.125]
- [0.0]
- [0.0]
- [0.0]
C:
- [0.0, 0.0, 0.0, 1.065e-05]
- [0.0, -0.0559, 0.1115, -0.1112]
D:
- [0.0]
- [0.0]
Q:
- [0.00046875, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0]
R:
- [1.83e-07, 0.0]
- [0.0, 0.00683]
parameters:
- name: rho1
  value: -3.8599
  std: 0.0016
  min: -.inf
  max: .inf
  fixed: false
- name: rho2
  value: 5.5895
  std: 0.0048
  min: -.inf
  max: .inf
  fixed: false
- name: rho3
  value: -3.5991
  std: 0.0047
  min: -.inf
  max: .inf
  fixed: false
- name: rho4
  value: 0.8695
  std: 0.0015
  min: -.inf
  max: .inf
  fixed: false
- name: rho5
  value: 1.332e-06
  std: 1.4e-08
  min: -.inf
  max: .inf
  fixed: false
- name: rho6
  value: -0.01397
  std: 0.00016
  min: -.inf
  max: .inf
  fixed: false
- name: rho7
  value: 0.02786
  std: 0.00032
  min: -.inf
  max: .inf
  fixed: false
- name: rho8
  value: -0.01389
  std: 0.00016
  min: -.inf
  max: .inf
  fixed: false
polynomial:
  type: tf
  denominator: [1, -3.8599, 5.5895, -3.5991, 0.8695]
  numerators:
  - [1.332e-06]
  - [-0.01397, 0.02786, -0.01389]
provenance:
  method: printed in seed 001 (greyest of the shared-denominator transfer functions)
  source: shared/seeds/001
  fit_percent:
    position: 99.55
    acceleration: 97.39
  note: W = B Q B' with the seed's refined Q = 0.03; V as measured
