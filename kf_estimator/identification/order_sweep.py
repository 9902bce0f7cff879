"""The seed-001 transfer-function order sweep (numerator orders x denominator order -> FIT).

For every denominator order n and every tuple of numerator orders (one per output) the
shared-denominator TF structure (:mod:`kf_estimator.identification.structures.shared_tf`) is
estimated by :func:`~kf_estimator.identification.greybox.greyest` from the Steiglitz-McBride
least-squares start, simulated on the evaluation data, and scored per output with the seed's
FIT (``metrics.fit_energy_percent``) and MATLAB's NRMSE fit. Combinations with a numerator order
above the denominator order are improper and reported as ``"n/a"`` (the seed's N/A cells).
A model whose simulation diverges -- not finite, or finite but from an unstable model (a FIT
of -8e7 % is not a fit) -- is reported as ``"failed: ... unstable ..."``, never ``"ok"``.
The table is a list of plain dict rows; plotting the heat map is the report's job.
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from ..data.dataset import IOData
from .errors import IdentificationError
from .greybox import greyest
from .metrics import fit_energy_percent, fit_percent
from .simulate import simulate
from .structures import shared_tf
from .validation import stability

SEED_DEN_ORDERS = (1, 2, 3, 4)
SEED_NUM_ORDERS = ((0, 0), (0, 1), (0, 2), (0, 3))


def order_sweep(data: IOData | Sequence[IOData], den_orders: Sequence[int] = SEED_DEN_ORDERS,
                num_orders: Sequence[Sequence[int]] = SEED_NUM_ORDERS,
                output_covariance: np.ndarray | None = None,
                validation: IOData | Sequence[IOData] | None = None,
                progress: Callable[[str], None] | None = None) -> list[dict]:
    """Rows {den_order, num_orders, status ("ok" | "n/a" | "failed: ..."), fit_energy_percent
    (p,), fit_percent (p,), n_parameters, fpe, seconds, theta} for every combination.

    data        estimation record(s), one input and p outputs, same Ts
    validation  record(s) the fits are computed on (default: the estimation data, as the seed)
    """
    recs = [data] if isinstance(data, IOData) else list(data)
    if not recs:
        raise IdentificationError("order sweep: no data records given")
    if recs[0].m != 1:
        raise IdentificationError(f"order sweep: expected one input, data '{recs[0].name}' has {recs[0].m}")
    evals = recs if validation is None else ([validation] if isinstance(validation, IOData) else list(validation))
    p, Ts = recs[0].p, recs[0].Ts
    say = progress or (lambda _msg: None)
    rows: list[dict] = []
    for n in den_orders:
        for nums in num_orders:
            nums = [int(m) for m in nums]
            if len(nums) != p:
                raise IdentificationError(f"order sweep: numerator orders {nums} need one order per output ({p})")
            row = {"den_order": int(n), "num_orders": nums, "status": "n/a",
                   "fit_energy_percent": [float("nan")] * p, "fit_percent": [float("nan")] * p,
                   "n_parameters": n + sum(m + 1 for m in nums), "fpe": float("nan"), "seconds": 0.0,
                   "theta": []}
            rows.append(row)
            if max(nums) > n:
                continue
            start = time.perf_counter()
            try:
                st = shared_tf.structure(n, nums, Ts, data=recs, output_covariance=output_covariance)
                res = greyest(recs, st)
                y = np.vstack([d.y for d in evals])
                ysim = np.vstack([simulate(res.model, d.u) for d in evals])
                stab = stability(res.model)
                if not stab.stable or not np.all(np.isfinite(ysim)):
                    raise IdentificationError(
                        f"the estimated model is unstable (stability margin {stab.margin:.3g}; "
                        "its simulation diverges)")
                row.update(status="ok", fit_energy_percent=fit_energy_percent(y, ysim).tolist(),
                           fit_percent=fit_percent(y, ysim).tolist(), fpe=float(res.criteria["fpe"]),
                           theta=res.theta.tolist())
            except (IdentificationError, ValueError, np.linalg.LinAlgError) as exc:
                row["status"] = f"failed: {exc}"
            row["seconds"] = time.perf_counter() - start
            say(f"order sweep: den {n}, num {nums}: {row['status']} "
                f"FIT {np.round(row['fit_energy_percent'], 2).tolist()} %")
    return rows
