"""filterpy's EKF without the rest of filterpy, and without ``scipy.stats`` until used.

Two imports the daemon pays for at every start and never uses:

- filterpy's package ``__init__`` files import all of filterpy (the discrete Bayes filter
  pulls in ``scipy.ndimage``, the kalman package every filter it has): about 0.2-0.5 s.
  :func:`import_filterpy_ekf` loads ``filterpy.kalman.EKF`` with stand-ins for the packages
  ``filterpy`` and ``filterpy.kalman`` (their search path, not their ``__init__``), so only
  the EKF module and what it imports itself (``filterpy.common``, ``filterpy.stats``) run.
  The stand-ins are removed after the import: a later ``import filterpy.kalman`` runs the
  real ``__init__`` files, which find the modules already loaded (the same class).
- filterpy's EKF module imports ``filterpy.stats``, which does ``from scipy.stats import
  norm, multivariate_normal`` and probes ``multivariate_normal.logpdf(1, 1, 1,
  allow_singular=True)`` at import time (to learn whether SciPy knows ``allow_singular``;
  every SciPy since 0.17 does). ``scipy.stats`` is the costliest import of all: about 0.6 s
  and 35 MiB, and the daemon never uses it (the EKF's likelihood properties, its only users,
  are never read). During the import a stand-in ``scipy.stats`` sits in ``sys.modules``:
  names taken from it are proxies that import the real module the first time they are used,
  except for the import-time probe itself, answered without it. After the import the
  stand-in is removed, so any later ``import scipy.stats`` gets the real module; filterpy's
  own references to ``norm`` and ``multivariate_normal`` stay working proxies.

``tests/estimation/test_imports.py`` checks what is (not) loaded and that both stay usable.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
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
    """filterpy's ``ExtendedKalmanFilter`` class; the rest of filterpy and ``scipy.stats``
    left unloaded (unless something loaded them already)."""
    if _REAL in sys.modules or "filterpy" in sys.modules:
        from filterpy.kalman import ExtendedKalmanFilter

        return ExtendedKalmanFilter
    import scipy  # the package itself is light; only its stats subpackage is deferred

    spec = importlib.util.find_spec("filterpy")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("filterpy is not installed (pip install filterpy)")
    root = next(iter(spec.submodule_search_locations))
    packages = {"filterpy": root, "filterpy.kalman": os.path.join(root, "kalman")}
    probing = [True]
    sys.modules[_REAL] = _StandIn(probing)
    for name, path in packages.items():
        package = types.ModuleType(name)
        package.__path__ = [path]
        sys.modules[name] = package
    try:
        ekf = importlib.import_module("filterpy.kalman.EKF")
    finally:
        probing[0] = False
        for name in packages:
            del sys.modules[name]
        if isinstance(sys.modules.get(_REAL), _StandIn):
            del sys.modules[_REAL]
        if isinstance(vars(scipy).get("stats"), _StandIn):  # not getattr: scipy would import it
            delattr(scipy, "stats")
    return ekf.ExtendedKalmanFilter
