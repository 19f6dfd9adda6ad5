"""The weighted perturbation ``dX = W (x_state - x_ref)`` of theory.md section 4.

Position, velocity and angular-rate differences, the attitude error as the
rotation vector of ``q_ref^-1 q_state``, and selected Float64MultiArray
elements; with ``planar``, only what lies in the x-y plane: x, y, vx, vy, the
heading difference and the yaw rate (wheeled robots). Both arguments must be in
one frame already (:mod:`falm_monitor.core.frames`).
"""

from __future__ import annotations

import numpy as np

from ..config import ConfigError, MonitorConfig, element_weights, weight_matrix
from ..config.weights import matvec, matvec_batch
from ..interfaces import COMPONENTS, TYPES
from .fields import Fields
from .rotations import (
    attitude_error,
    attitude_error_batch,
    wrap_angle,
    yaw_batch,
)
from .rotations import yaw as yaw_of

_KEY = {"position": "pos", "velocity": "vel", "angular_rate": "rate", "array": "arr"}
_AXES = {"position": "xyz", "velocity": "xyz", "attitude": "xyz", "angular_rate": "xyz"}
_PLANAR_AXES = {"position": "xy", "velocity": "xy", "attitude": ("yaw",),
                "angular_rate": "z"}


class Perturbation:
    """``dX = W (state - reference)`` for the configured components.

    W is diagonal (``weights`` per element) or a full matrix (``weights`` with n*n
    values: :func:`~falm_monitor.config.weight_matrix`), applied by one rule on both
    paths (:func:`~falm_monitor.config.weights.matvec` and its batch twin).

    Raises ConfigError at construction when a component is not carried by the
    state or the reference type, or the weights do not fit.
    """

    def __init__(self, config: MonitorConfig) -> None:
        comps = list(config.components)
        for role, typ in (("state", config.state_type), ("reference", config.reference_type)):
            missing = [c for c in comps if c not in TYPES[typ].provides]
            if missing:
                both = [c for c in COMPONENTS if c in TYPES[config.state_type].provides
                        and c in TYPES[config.reference_type].provides]
                fix = f": --components {','.join(both)}" if both else ""
                raise ConfigError(
                    f"parameter 'components': {role} type {typ.rsplit('/', 1)[-1]} does not "
                    f"carry {', '.join(missing)} (it has: "
                    f"{', '.join(sorted(TYPES[typ].provides))}){fix}")
        self.components = comps
        self.planar = bool(config.planar)
        self.indices = tuple(int(i) for i in config.array_indices)
        full = element_weights(config)
        self.dim = len(full)
        self.weights = tuple(full)  # per element (a full matrix: its diagonal)
        self.weight_array = np.array(full)
        W = weight_matrix(config)  # None: the per-element form (a diagonal matrix too)
        self.matrix = None if W is None else tuple(tuple(float(v) for v in row) for row in W)
        axes = _PLANAR_AXES if self.planar else _AXES
        self.labels = [f"{c}[{i}]" if c == "array" else f"{c}.{a}"
                       for c in comps
                       for i, a in (zip(self.indices, self.indices) if c == "array"
                                    else enumerate(axes[c]))]

    def vector(self, s: Fields, r: Fields) -> list[float]:
        """Return the weighted perturbation of a state and an (interpolated) reference."""
        out: list[float] = []
        planar = self.planar
        for c in self.components:
            if c == "attitude":
                if planar:
                    out.append(wrap_angle(yaw_of(s.quat) - yaw_of(r.quat)))
                else:
                    out.extend(attitude_error(r.quat, s.quat))
                continue
            a, b = getattr(s, _KEY[c]), getattr(r, _KEY[c])
            if planar and c != "array":
                if c == "angular_rate":
                    out.append(a[2] - b[2])
                else:
                    out.extend((a[0] - b[0], a[1] - b[1]))
            else:
                out.extend(x - y for x, y in zip(a, b))
        if self.matrix is not None:
            return matvec(self.matrix, out)
        return [v * wi for v, wi in zip(out, self.weights)]

    def vectors(self, s: dict[str, np.ndarray], r: dict[str, np.ndarray]) -> np.ndarray:
        """Vectorised :meth:`vector` over arrays of fields (N, k) -> (N, dim)."""
        cols = []
        planar = self.planar
        for c in self.components:
            if c == "attitude":
                if planar:
                    cols.append(wrap_angle(yaw_batch(s["quat"]) - yaw_batch(r["quat"]))
                                [:, None])
                else:
                    cols.append(attitude_error_batch(r["quat"], s["quat"]))
                continue
            d = s[_KEY[c]] - r[_KEY[c]]
            if planar and c != "array":
                d = d[:, 2:3] if c == "angular_rate" else d[:, :2]
            cols.append(d)
        raw = np.concatenate(cols, axis=1)
        if self.matrix is not None:
            return matvec_batch(self.matrix, raw)
        return raw * self.weight_array
