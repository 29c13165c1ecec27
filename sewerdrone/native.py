"""Load the optional C kernels that setup.py builds next to their Python packages.

The kernels are plain shared libraries (no Python API) called through ctypes; callers check shapes,
dtypes and contiguity before every call, and keep a NumPy/OpenCV fallback for when the library is
missing (an install without a compiler). ``SEWERDRONE_NO_NATIVE=1`` forces the fallbacks (tests
compare both paths); a comma-separated list of module names (``SEWERDRONE_NO_NATIVE=onboard.descent._shaft_c``)
forces only theirs, for A/B runs of one kernel.
"""
from __future__ import annotations

import ctypes
import importlib.machinery
import importlib.util
import logging
import os
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)

ABI_VERSION = 1
_cache: dict[str, ctypes.CDLL | None] = {}
_why: dict[str, str] = {}


def disabled(module: str | None = None) -> bool:
    """Whether SEWERDRONE_NO_NATIVE forces the fallback of ``module`` (of every kernel when None)."""
    value = os.environ.get("SEWERDRONE_NO_NATIVE", "").strip()
    if value in ("", "0"):
        return False
    names = {name.strip() for name in value.split(",")}
    if not all("." in name for name in names):  # "1" (or any other word): every kernel, as ever
        return True
    return module is None or module in names


def load(module: str) -> ctypes.CDLL | None:
    """The shared library built for ``module`` (e.g. ``"sim._render_c"``), or None with a logged reason."""
    if module in _cache:
        return _cache[module]
    lib = None
    if disabled(module):
        _why[module] = "disabled by SEWERDRONE_NO_NATIVE"
    else:
        package, _, name = module.rpartition(".")
        spec = importlib.util.find_spec(package)
        dirs = list(spec.submodule_search_locations or []) if spec else []
        path = next((Path(d) / (name + s) for d in dirs for s in importlib.machinery.EXTENSION_SUFFIXES
                     if (Path(d) / (name + s)).is_file()), None)
        if path is None:
            _why[module] = f"{module} is not built (pip install -e . builds it; needs a C compiler)"
        else:
            try:
                lib = ctypes.CDLL(str(path))
                if lib.sd_abi_version() != ABI_VERSION:
                    _why[module] = f"{path.name} is stale (ABI {lib.sd_abi_version()}, need {ABI_VERSION}); reinstall"
                    lib = None
            except (OSError, AttributeError) as exc:
                _why[module] = f"cannot load {path}: {exc}"
                lib = None
    if lib is None:
        log.warning("native kernels unavailable, using the slower fallback: %s", _why[module])
    _cache[module] = lib
    return lib


def why_missing(module: str) -> str:
    """Why ``load(module)`` returned None ('' when it did not)."""
    return _why.get(module, "")


_bound: dict[str, ctypes.CDLL | None] = {}


def bound(module: str, what: str, signatures: Callable[[], dict[str, tuple[list, object]]]) -> ctypes.CDLL | None:
    """:func:`bind` once per ``module`` and kept: what a kernel's callers ask for every frame.
    ``signatures`` builds the entry points' declarations on the first call only."""
    if module not in _bound:
        _bound[module] = bind(module, what, signatures())
    return _bound[module]


def bind(module: str, what: str, signatures: dict[str, tuple[list, object]]) -> ctypes.CDLL | None:
    """:func:`load` ``module`` with each entry point of ``signatures`` (name → (argtypes, restype))
    declared; None, with the reason for :func:`why_missing`, when it is not loaded or lacks one of them
    (a stale build). ``what`` names the kernel's work in that reason. Callers keep the result."""
    lib = load(module)
    if lib is not None and not all(hasattr(lib, name) for name in signatures):
        _why[module] = f"{module.rpartition('.')[2]} lacks {what}'s entry points (stale build); reinstall"
        log.warning("native kernels unavailable, using the slower fallback: %s", _why[module])
        return None
    if lib is not None:
        for name, (argtypes, restype) in signatures.items():
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = argtypes, restype
    return lib
