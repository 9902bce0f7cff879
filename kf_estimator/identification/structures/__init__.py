"""Registry of grey-box structures: a NAME or ``"module:function"`` -> GreyStructure.

Registered names: ``robot_arm_flexible`` (seed 000), ``uav_lateral`` (seed 001),
``shared_tf`` (one input, shared-denominator discrete transfer functions; needs
``den_order``, ``num_orders``, ``Ts``). Keyword options are passed to the factory; so is
``data`` (the estimation records) when the factory takes a ``data`` argument (initial guesses
computed from data, e.g. the least-squares prefit of the transfer-function structures).
"""
from __future__ import annotations

import importlib
import inspect
from typing import Any

from ..errors import IdentificationError
from ..grey_structure import GreyStructure

REGISTRY: dict[str, str] = {
    "robot_arm_flexible": "kf_estimator.identification.structures.robot_arm_flexible:structure",
    "uav_lateral": "kf_estimator.identification.structures.uav_lateral:structure",
    "shared_tf": "kf_estimator.identification.structures.shared_tf:structure",
}


def get_structure(spec: str, data: Any = None, **options: Any) -> GreyStructure:
    """The GreyStructure named ``spec`` (registered name or ``"package.module:function"``)."""
    target = REGISTRY.get(spec, spec)
    if ":" not in target:
        raise IdentificationError(
            f"grey structure {spec!r}: not a registered name ({', '.join(sorted(REGISTRY))}) "
            "and not of the form 'package.module:function'"
        )
    module_name, func_name = target.split(":", 1)
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise IdentificationError(f"grey structure {spec!r}: cannot import module '{module_name}': {exc}") from None
    factory = getattr(module, func_name, None)
    if not callable(factory):
        raise IdentificationError(f"grey structure {spec!r}: module '{module_name}' has no function '{func_name}'")
    if data is not None and "data" in inspect.signature(factory).parameters:
        options = {**options, "data": data}
    result = factory(**options)
    if not isinstance(result, GreyStructure):
        raise IdentificationError(
            f"grey structure {spec!r}: '{target}' returned {type(result).__name__}, expected a GreyStructure"
        )
    return result
