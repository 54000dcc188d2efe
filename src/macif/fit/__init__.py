"""Circle fits of stem sections: one module per method, one result type, one dispatcher.

Methods (names used everywhere, API and CLI):

``lsq``
    Geometric least squares in the reduced form 3DFin uses as "LS" (:mod:`macif.fit.lsq`).
``kasa``, ``pratt``, ``taubin``, ``hyper``
    Algebraic fits (:mod:`macif.fit.algebraic`).
``hyper_rlts``
    HyperRLTS, MACiF's initial fit (:mod:`macif.fit.hyper_rlts`).
``rht``
    Randomized Hough transform as 3D Forest implements it (:mod:`macif.fit.rht`).
``3dfin``
    3DFin-style fit with its quality checks and clustering retry (:mod:`macif.fit.threedfin`).
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module
from typing import Any

import numpy.typing as npt

from .._typing import RNGLike
from .._validation import check_rng
from ..errors import InvalidInputError
from ._result import CircleFit

# method name -> (module, function, takes a random generator)
_METHODS: dict[str, tuple[str, str, bool]] = {
    "lsq": ("lsq", "fit_circle_lsq", False),
    "kasa": ("algebraic", "fit_circle_algebraic", False),
    "pratt": ("algebraic", "fit_circle_algebraic", False),
    "taubin": ("algebraic", "fit_circle_algebraic", False),
    "hyper": ("algebraic", "fit_circle_algebraic", False),
    "hyper_rlts": ("hyper_rlts", "fit_circle_hyper_rlts", True),
    "rht": ("rht", "fit_circle_rht", True),
    "3dfin": ("threedfin", "fit_circle_3dfin", False),
}
_ALIASES = {"hyper-rlts": "hyper_rlts", "ls": "lsq", "3DFin": "3dfin"}

#: Every method name :func:`fit_circle` accepts.
METHODS: tuple[str, ...] = tuple(_METHODS)


def canonical_method(method: str) -> str:
    """The canonical name of a method (``"hyper-rlts"`` -> ``"hyper_rlts"``)."""
    name = _ALIASES.get(method, method)
    if name not in _METHODS:
        raise InvalidInputError(
            f"unknown circle-fit method {method!r}; choose one of {', '.join(METHODS)}"
        )
    return name


def get_fitter(method: str) -> Callable[..., CircleFit]:
    """The fitting function of ``method``."""
    module, function, _ = _METHODS[canonical_method(method)]
    return getattr(import_module(f"{__name__}.{module}"), function)  # type: ignore[no-any-return]


def fit_circle(xy: npt.ArrayLike, method: str = "hyper_rlts", *, seed: RNGLike = None, **options: Any) -> CircleFit:
    """Fit a circle to planar points with the named method.

    Parameters
    ----------
    xy : array-like of shape (n_points, 2)
        Planar coordinates, metres.
    method : str, default="hyper_rlts"
        One of :data:`METHODS` (``"hyper-rlts"`` is accepted too).
    seed : {numpy.random.Generator, int, None}, default=None
        Random source of the randomised methods (``hyper_rlts``, ``rht``); ignored by the others,
        but checked by all (an int must be >= 0).
    **options
        Passed to the method's function (see its docstring).

    Returns
    -------
    CircleFit
        Never raises on numerical failure: ``success=False`` with a message instead.

    Raises
    ------
    InvalidInputError
        Unknown method; points not of shape (n, 2), not finite or beyond
        :data:`~macif._validation.MAX_COORDINATE_M`; a negative or non-integer seed.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    >>> xy = np.c_[0.15 * np.cos(t), 0.15 * np.sin(t)]
    >>> round(fit_circle(xy, "lsq").radius_m, 6)
    0.15
    """
    name = canonical_method(method)
    rng = check_rng(seed)
    module, function, randomised = _METHODS[name]
    fitter = getattr(import_module(f"{__name__}.{module}"), function)
    if module == "algebraic":
        options.setdefault("variant", name)
    if randomised:
        options["rng"] = rng
    return fitter(xy, **options)  # type: ignore[no-any-return]


__all__ = ["METHODS", "CircleFit", "canonical_method", "fit_circle", "get_fitter"]
