"""The compiler of the controller's 1 kHz kernels, and the small vector helpers they share.

Every rule module (:mod:`pid`, :mod:`friction`, :mod:`normal`, :mod:`sources`, :mod:`vmp`,
:mod:`impedance`, :mod:`dynamics`, :mod:`safety`) writes its per-tick arithmetic as functions
compiled by numba (:func:`kernel`) over preallocated float64 arrays; its Python class calls them
on its own arrays (what the module's tests exercise), and :mod:`force_impedance` composes them
into one compiled tick over one state buffer, so a tick is one call from Python besides
Pinocchio's.

``kernel`` is ``numba.njit`` with the on-disk cache (``cache=True``): the machine code is
written beside each module in ``__pycache__`` the first time a process compiles it and loaded
from there by every later process (``NUMBA_CACHE_DIR`` moves it, e.g. for a read-only checkout;
numba then also falls back to a user cache of its own). ``make setup`` compiles them once
(``services.controller.service.warm_up``). Two numerical settings hold for every kernel: no
fast-math (no reassociation: each sum in the order written) and numpy's error model (a division
by zero gives ±inf or NaN as a numpy division does, which the torque guard then replaces,
instead of an exception).
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numba
from numba.core import caching

_PACKAGE = Path(__file__).resolve().parent
KERNEL_MODULES = (
    "jit.py",
    "pid.py",
    "friction.py",
    "normal.py",
    "vmp.py",
    "sources.py",
    "impedance.py",
    "dynamics.py",
    "safety.py",
    "force_impedance.py",
    "wire.py",
)
"""The modules whose kernels the tick compiles together (one inlines another's)."""
_MESSAGES = _PACKAGE.parent.parent / "common" / "messages.py"  # wire.py's tables come from it
_STAMP: list[bytes] = []


def _package_stamp() -> bytes:
    """A digest of the kernel modules and of the message schema: the source stamp of each
    kernel's cache (computed once per process)."""
    if not _STAMP:
        h = hashlib.sha256()
        for path in [*(_PACKAGE / name for name in KERNEL_MODULES), _MESSAGES]:
            h.update(path.name.encode())
            h.update(path.read_bytes() if path.exists() else b"")
        _STAMP.append(h.digest())
    return _STAMP[0]


class _PackageStamp:
    """Mixin of a numba cache locator: a kernel's cached machine code is valid while none of
    :data:`KERNEL_MODULES` and ``common/messages.py`` changed. numba's own stamp is the
    kernel's file alone, and the tick's kernel inlines the rule modules' kernels (and wire.py
    compiles in tables derived from the message schema): after an edit of one of those, a
    stamp of the kernel's own file would load stale code."""

    @classmethod
    def from_function(cls, py_func, py_file):
        if Path(py_file).resolve().parent != _PACKAGE:
            return None  # another package's function: numba's own locators
        return super().from_function(py_func, py_file)

    def get_source_stamp(self):
        return _package_stamp()


_LOCATORS = [
    type(f"Package{cls.__name__}", (_PackageStamp, cls), {})
    for cls in (
        caching.UserProvidedCacheLocator,  # NUMBA_CACHE_DIR
        caching.InTreeCacheLocator,  # __pycache__ beside the module, if writable
        caching.UserWideCacheLocator,  # else the user's cache directory
    )
]
caching.CacheImpl._locator_classes = [*_LOCATORS, *caching.CacheImpl._locator_classes]

_OPTIONS = {"error_model": "numpy", "nogil": True}


def kernel(fn):
    """Decorator of a compiled 1 kHz kernel (see the module docstring): ``numba.njit`` with
    the on-disk cache, or without it where no cache directory is writable."""
    try:
        return numba.njit(cache=True, **_OPTIONS)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(cache=False, **_OPTIONS)(fn)


@kernel
def dot3(a, b) -> float:
    """a · b of the first three components, summed left to right."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@kernel
def norm3(a) -> float:
    """|a| of the first three components."""
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


@kernel
def cross3(a, b, out) -> None:
    """out = a × b (3,); ``out`` must not be ``a`` or ``b``."""
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@kernel
def unit3(v) -> None:
    """v /= |v| in place, unless |v| < 1e-12 (no direction: v is left as it is)."""
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n > 1e-12:
        v[0] = v[0] / n
        v[1] = v[1] / n
        v[2] = v[2] / n


@kernel
def turn_towards3(a, b, cos_max: float, sin_max: float, out) -> None:
    """out = unit a turned towards unit b by at most the angle of (``cos_max``, ``sin_max``):
    b itself within it, a when the two are exactly opposite (``common.spatial.turn_towards``).
    ``out`` may be ``b`` but not ``a``."""
    if a[0] * b[0] + a[1] * b[1] + a[2] * b[2] >= cos_max:
        out[0], out[1], out[2] = b[0], b[1], b[2]
        return
    x = a[1] * b[2] - a[2] * b[1]
    y = a[2] * b[0] - a[0] * b[2]
    z = a[0] * b[1] - a[1] * b[0]
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        out[0], out[1], out[2] = a[0], a[1], a[2]
        return
    x, y, z = x / s, y / s, z / s  # the unit axis ⟂ a
    k0 = y * a[2] - z * a[1]
    k1 = z * a[0] - x * a[2]
    k2 = x * a[1] - y * a[0]
    out[0] = a[0] * cos_max + k0 * sin_max
    out[1] = a[1] * cos_max + k1 * sin_max
    out[2] = a[2] * cos_max + k2 * sin_max


@kernel
def exp3(w0: float, w1: float, w2: float, out) -> None:
    """out (3, 3) = exp([w]×), the rotation by the vector w (Rodrigues; a second-order series
    below 1e-6 rad, where the closed form loses its digits)."""
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    t = math.sqrt(t2)
    if t < 1e-6:
        a = 1.0 - t2 / 6.0
        b = 0.5 - t2 / 24.0
    else:
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / t2
    out[0, 0] = 1.0 - b * (w1 * w1 + w2 * w2)
    out[1, 1] = 1.0 - b * (w0 * w0 + w2 * w2)
    out[2, 2] = 1.0 - b * (w0 * w0 + w1 * w1)
    out[0, 1] = b * w0 * w1 - a * w2
    out[1, 0] = b * w0 * w1 + a * w2
    out[0, 2] = b * w0 * w2 + a * w1
    out[2, 0] = b * w0 * w2 - a * w1
    out[1, 2] = b * w1 * w2 - a * w0
    out[2, 1] = b * w1 * w2 + a * w0


@kernel
def log3(R, out) -> None:
    """out (3,) = log(R), the rotation vector of the rotation matrix R (3, 3), angle in
    [0, π]; near π from the diagonal (where the antisymmetric part vanishes)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = 0.5 * (tr - 1.0)
    c = 1.0 if c > 1.0 else (-1.0 if c < -1.0 else c)
    t = math.acos(c)
    v0 = R[2, 1] - R[1, 2]
    v1 = R[0, 2] - R[2, 0]
    v2 = R[1, 0] - R[0, 1]
    if t < 1e-6:
        f = 0.5 + t * t / 12.0  # t / (2 sin t), its series
    elif t < math.pi - 1e-6:
        f = 0.5 * t / math.sin(t)
    else:  # t ≈ π: the axis from the symmetric part, its sign from the antisymmetric one
        i = 0
        if R[1, 1] > R[i, i]:
            i = 1
        if R[2, 2] > R[i, i]:
            i = 2
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(max(R[i, i] - R[j, j] - R[k, k] + 1.0, 0.0))
        u = [0.0, 0.0, 0.0]
        u[i] = 0.5 * s
        if s > 0.0:
            u[j] = 0.5 * (R[j, i] + R[i, j]) / s
            u[k] = 0.5 * (R[k, i] + R[i, k]) / s
        anti = (v0, v1, v2)
        if u[0] * anti[0] + u[1] * anti[1] + u[2] * anti[2] < 0.0:
            u[0], u[1], u[2] = -u[0], -u[1], -u[2]
        out[0], out[1], out[2] = t * u[0], t * u[1], t * u[2]
        return
    out[0], out[1], out[2] = f * v0, f * v1, f * v2
