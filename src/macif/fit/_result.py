"""The one result type of every circle fit."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from .._typing import FloatArray


@dataclass(frozen=True, slots=True)
class CircleFit:
    """A fitted circle, or a failure that carries its reason.

    Attributes
    ----------
    x_m, y_m : float
        Centre, metres, in the frame of the input points. NaN when ``success`` is False.
    radius_m : float
        Radius, metres. NaN (never 0) when ``success`` is False.
    rmse_m : float
        Root-mean-square geometric residual ``|‖p - c‖ - r|`` over the points the method used
        for its final estimate (all points for least squares, the h-subset for HyperRLTS, the
        retained cluster for the 3DFin-style fit), metres.
    n_points : int
        Number of points given to the method.
    method : str
        Method name (``"lsq"``, ``"hyper_rlts"``, ...).
    success : bool
        False when the fit is numerically impossible (too few points, collinear, no convergence).
    message : str
        Why the fit failed, or a note; empty on plain success.
    quality : mapping of str to float
        Method-specific values (for example ``mse_m2`` for HyperRLTS, ``sector_occupancy`` and
        ``inner_points`` for the 3DFin-style fit).

    A ``CircleFit`` is truthy exactly when ``success`` is True, like scikit-image's
    ``FailedEstimation``.
    """

    x_m: float
    y_m: float
    radius_m: float
    rmse_m: float
    n_points: int
    method: str
    success: bool = True
    message: str = ""
    quality: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))

    def __post_init__(self) -> None:
        if not isinstance(self.quality, MappingProxyType):
            object.__setattr__(self, "quality", MappingProxyType(dict(self.quality)))

    def __bool__(self) -> bool:
        return self.success

    def __reduce__(self) -> tuple[type[CircleFit], tuple[Any, ...]]:
        """Pickled with its quality as a plain dict (a mappingproxy does not pickle), so fits
        travel to and from worker processes (multiprocessing, joblib, Dask)."""
        return (type(self), (self.x_m, self.y_m, self.radius_m, self.rmse_m, self.n_points,
                             self.method, self.success, self.message, dict(self.quality)))  # fmt: skip

    @property
    def center(self) -> FloatArray:
        """Centre as an array of shape (2,), metres."""
        return np.array([self.x_m, self.y_m])

    @property
    def diameter_m(self) -> float:
        """Diameter, metres (NaN on failure)."""
        return 2.0 * self.radius_m

    @classmethod
    def failure(cls, method: str, n_points: int, message: str, **quality: float) -> CircleFit:
        """A failed fit: NaN geometry, ``success=False`` and the reason."""
        nan = math.nan
        return cls(nan, nan, nan, nan, int(n_points), method, False, message, quality)

    def shifted(self, dx_m: float, dy_m: float) -> CircleFit:
        """The same circle with its centre moved by ``(dx_m, dy_m)``."""
        return CircleFit(
            self.x_m + dx_m,
            self.y_m + dy_m,
            self.radius_m,
            self.rmse_m,
            self.n_points,
            self.method,
            self.success,
            self.message,
            self.quality,
        )

    def as_dict(self) -> dict[str, Any]:
        """Plain dictionary (quality values flattened in), for tables and JSON."""
        out: dict[str, Any] = {
            "x_m": self.x_m,
            "y_m": self.y_m,
            "radius_m": self.radius_m,
            "rmse_m": self.rmse_m,
            "n_points": self.n_points,
            "method": self.method,
            "success": self.success,
            "message": self.message,
        }
        out.update(self.quality)
        return out


def geometric_residuals(xy: FloatArray, x_m: float, y_m: float, radius_m: float) -> FloatArray:
    """Signed geometric residuals ``‖p - c‖ - r`` of points ``xy`` (n, 2), metres."""
    return np.hypot(xy[:, 0] - x_m, xy[:, 1] - y_m) - radius_m
