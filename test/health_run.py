"""Long runs of one estimator on a seed-000 model, checking its covariance (not a test module).

Shared by ``test/test_numerical_health.py`` (~20,000 steps) and ``bench/numerical_health.py``
(1,000,000 steps). The data is the known truth of the sampled model
(:func:`kf_estimator.estimators.common.discrete_system`: x+ = A x + B u + G w, y = C x + D u + v,
[w; v] jointly Gaussian with the model's Q, R, N) driven by a white torque, so a healthy filter
is also consistent: its NIS mean lies in the chi-square band. Checked on every step: x, P and
y(k|k-1) finite; every ``check_every`` steps: P symmetric (max |P - P'| / scale) and its
smallest eigenvalue over ``scale = max(max |P|, max |G Q G'|)`` (the magnitudes the recursion
combines): >= -1e-9 is positive semi-definite to round-off. (For the seed-000 innovations
models the exact P(k|k) tends to 0, so "positive definite" can only hold to round-off.)
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from estimator_cases import independent_noise, seed_model, simulate
from scipy.stats import chi2

from kf_estimator.estimators import armax_tvkf  # noqa: F401  (registers the "armax" kind)
from kf_estimator.estimators.common import discrete_system
from kf_estimator.estimators.factory import build_estimator
from kf_estimator.model.statespace import StateSpaceModel

#: seed-000 model files and the prediction period used for the continuous ones (s); a name with the
#: suffix INDEPENDENT is the discrete model with its noise made independent (see :func:`health_model`)
INDEPENDENT = "+independent"
MODELS = {"seed000_linsys2": None, "seed000_linsys1_continuous": 0.005, "seed000_greybox_continuous": 0.005,
          "seed000_bj_ss": None, "seed000_linsys2" + INDEPENDENT: None}
#: estimator configurations: name -> (factory kind, options)
CONFIGS: dict[str, tuple[str, dict[str, Any]]] = {
    "kalman": ("kalman", {}),
    "kalman_steady": ("kalman", {"steady_state": True}),
    "ekf": ("ekf", {}),
    "ukf": ("ukf", {}),
    "pf": ("pf", {"particles": 200, "seed": 0}),
    "armax": ("armax", {"orders": [2, 2, 2, 1]}),
}


@dataclass
class HealthResult:
    """Figures of one run; ``min_eig_rel`` = min over checks of lambda_min(P) / scale (module docstring)."""

    config: str
    model: str
    steps: int
    checks: int = 0
    nonfinite_steps: int = 0
    max_asym_rel: float = 0.0
    min_eig_rel: float = math.inf
    resets: int = 0
    nis_mean: float = math.nan
    nis_band: tuple[float, float] = (math.nan, math.nan)
    corrections: int = 0
    first_bad_step: int = -1
    us_per_step: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def consistent(self) -> bool:
        """NIS mean inside its 99.9 % chi-square band."""
        return self.nis_band[0] <= self.nis_mean <= self.nis_band[1]


def health_model(model_name: str) -> StateSpaceModel:
    """The seed model ``model_name`` (a key of MODELS). With the INDEPENDENT suffix: the discrete
    innovations model x+ = A x + B u + K e, y = C x + e with the process noise K w drawn apart from
    the measurement noise v (G = K, Q = R = Lambda, N = 0; the particle filter's path without
    decorrelation)."""
    if not model_name.endswith(INDEPENDENT):
        return seed_model(model_name)
    return independent_noise(seed_model(model_name[:-len(INDEPENDENT)]), model_name)


def build(config: str, model_name: str) -> Any:
    """The estimator ``config`` (see CONFIGS) on the seed model ``model_name``."""
    kind, options = CONFIGS[config]
    return build_estimator(kind, health_model(model_name), prediction_period=MODELS[model_name], **options)


def health_run(config: str, model_name: str, steps: int, check_every: int = 100, seed: int = 0,
               chunk: int = 50_000) -> HealthResult:
    """Run ``steps`` steps of ``config`` on ``model_name`` and collect the figures (module docstring)."""
    est = build(config, model_name)
    s = discrete_system(health_model(model_name), MODELS[model_name])
    GQG = s.G @ s.Q @ s.G.T
    noise_scale = float(np.max(np.abs(GQG)))
    res = HealthResult(config=config, model=model_name, steps=steps)
    nis_sum, nis_dof = 0.0, 0
    x = np.zeros(s.n)
    t_run = 0.0
    for start in range(0, steps, chunk):
        n = min(chunk, steps - start)
        u, y, X = simulate(s.A, s.B, s.C, s.D, s.G, s.Q, s.R, s.N, n + 1, seed=seed + start, x0=x, u_std=0.1)
        x = X[n]
        t0 = time.perf_counter()
        for i in range(n):
            k = start + i
            r = est.step(u[i], y[i])
            if not (math.isfinite(float(r.x.sum())) and math.isfinite(float(r.P.sum()))
                    and math.isfinite(float(r.y_pred.sum()))):
                res.nonfinite_steps += 1
                if res.first_bad_step < 0:
                    res.first_bad_step = k
            if r.corrected and k >= steps // 10 and math.isfinite(r.nis):
                nis_sum += r.nis
                nis_dof += r.n_measured
                res.corrections += 1
            if k % check_every == 0:
                P = np.asarray(r.P, dtype=float)
                scale = max(float(np.max(np.abs(P))), noise_scale)
                if math.isfinite(scale) and scale > 0.0:
                    res.checks += 1
                    res.max_asym_rel = max(res.max_asym_rel, float(np.max(np.abs(P - P.T))) / scale)
                    lam = np.linalg.eigvalsh(0.5 * (P + P.T))
                    res.min_eig_rel = min(res.min_eig_rel, float(lam[0]) / scale)
        t_run += time.perf_counter() - t0
    res.resets = int(est.health.resets)
    res.us_per_step = 1e6 * t_run / max(steps, 1)
    if res.corrections:
        res.nis_mean = nis_sum / res.corrections
        low, high = chi2.ppf([0.0005, 0.9995], nis_dof) / res.corrections
        res.nis_band = (float(low), float(high))
    return res
