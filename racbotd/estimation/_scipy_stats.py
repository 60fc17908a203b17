"""filterpy without loading ``scipy.stats`` until someone uses it.

filterpy's EKF module imports ``filterpy.stats``, which does ``from scipy.stats import norm,
multivariate_normal`` and probes ``multivariate_normal.logpdf(1, 1, 1, allow_singular=True)``
at import time (to learn whether SciPy knows ``allow_singular``; every SciPy since 0.17
does). ``scipy.stats`` is the costliest import of the daemon: about 0.6 s of its start-up
and 35 MiB of its memory, and the daemon never uses it (the EKF's likelihood properties,
the only users, are never read).

:func:`import_filterpy_ekf` imports filterpy's ``ExtendedKalmanFilter`` with a stand-in
``scipy.stats`` in ``sys.modules``: names taken from it are proxies that import the real
module the first time they are used, except for the import-time probe itself, which is
answered without it. After the import the stand-in is removed, so any later ``import
scipy.stats`` gets the real module; filterpy's own references to ``norm`` and
``multivariate_normal`` stay working proxies (a test checks both).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import Any

__all__ = ["import_filterpy_ekf"]

_REAL = "scipy.stats"


class _Proxy:
    """A name of ``scipy.stats``, resolved on first use (attribute access or call)."""

    __slots__ = ("_path", "_probing")

    def __init__(self, path: tuple[str, ...], probing: list[bool]) -> None:
        self._path = path
        self._probing = probing

    def _resolve(self) -> Any:
        obj: Any = importlib.import_module(_REAL)
        for part in self._path:
            obj = getattr(obj, part)
        return obj

    def __getattr__(self, name: str) -> Any:
        if self._probing[0]:
            return _Proxy((*self._path, name), self._probing)
        return getattr(self._resolve(), name)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self._probing[0]:
            return 0.0  # filterpy's import-time feature probe: allow_singular is supported
        return self._resolve()(*args, **kwargs)


class _StandIn(types.ModuleType):
    def __init__(self, probing: list[bool]) -> None:
        super().__init__(_REAL)
        self._probing = probing

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        return _Proxy((name,), self._probing)


def import_filterpy_ekf() -> type:
    """filterpy's ``ExtendedKalmanFilter`` class, ``scipy.stats`` left unloaded."""
    if _REAL in sys.modules or "filterpy.kalman" in sys.modules:
        from filterpy.kalman import ExtendedKalmanFilter

        return ExtendedKalmanFilter
    import scipy  # the package itself is light; only its stats subpackage is deferred

    probing = [True]
    sys.modules[_REAL] = _StandIn(probing)
    try:
        from filterpy.kalman import ExtendedKalmanFilter
    finally:
        probing[0] = False
        if isinstance(sys.modules.get(_REAL), _StandIn):
            del sys.modules[_REAL]
        if isinstance(vars(scipy).get("stats"), _StandIn):  # not getattr: scipy would import it
            delattr(scipy, "stats")
    return ExtendedKalmanFilter
