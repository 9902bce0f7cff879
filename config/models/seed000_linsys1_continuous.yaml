format: kf_estimator/model/v1
name: seed000_linsys1
domain: continuous
inputs:
- name: torque
  unit: N m
outputs:
- name: motor_speed
  unit: rad/s
A:
- [-10.23, -34.14, 9.669, -3.467, 4.134, 22.53, -6.348]
- [2.111, -61.48, -133.3, -124.3, 18.54, 2.223, 69.06]
- [20.5, 189.9, -16.59, -35.33, 13.29, -25.67, 16.48]
- [-16.36, 86.7, 78.9, -11.04, 84.22, -31.36, 113.8]
- [-1.54, 16.24, -17.36, -80.65, -24.82, 41.52, -71.55]
- [-26.95, -108.9, 79.27, 70.97, 32.15, -49.01, 555.9]
- [1.59, 3.371, 12.31, -22.04, -22.46, 7.566, -132.4]
B:
- [-0.1109]
- [-0.1055]
- [0.07218]
- [-0.1894]
- [0.1187]
- [-0.9121]
- [0.2937]
C:
- [-852.0, 45.74, -28.32, -22.72, -11.58, 8.592, -1.034]
D:
- [0.0]
K:
- [-2.993]
- [-2.95]
- [16.37]
- [-15.28]
- [-3.674]
- [2.207]
- [-12.88]
noise_variance:
- [0.007405000000000001]
provenance:
  method: printed in seed 000 (MATLAB ssest)
  source: shared/seeds/000
  fit_estimation_percent: 94.22
  FPE: 1.481
  MSE: 1.45
  note: 'continuous model: noise_variance is the innovation spectral density = printed FPE (per sample at Ts = 0.005 s) x
    0.005 s'
