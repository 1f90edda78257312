"""Via-points Movement Primitive (VMP, Zhou et al. 2019): y(x) = h(x) + f(x).

x ∈ [0, 1] is the canonical phase. The elementary trajectory h(x) is piecewise linear through
the start, the goal and any inserted via-points' residuals; the shape modulation
f(x) = Σᵢ ψᵢ(x) wᵢ / Σᵢ ψᵢ(x) is a normalised Gaussian-kernel model fitted to a demonstration.
Both parts are differentiable, so a VMP gives target position, velocity and acceleration (h is
piecewise linear: its second derivative is zero between the knots and is not counted at them).

For periodic motions (wiping loops) the kernels are von Mises bumps on the circle, so f is
periodic in x with period 1, and h is the anchor: start = goal. Translating the anchor moves the
whole pattern. Inserting a via-point (x_v, y_v) changes h only, so that y(x_v) = y_v exactly while
the learned shape is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.errors import ConfigError
from services.controller.jit import kernel

_TWO_PI = 2.0 * math.pi


@kernel
def vmp_unpack_k(v):
    """The arguments of :func:`vmp_eval_k` after the phase and its rate, as views of the
    packed VMP ``v`` (:meth:`VMP.packed`)."""
    k, dim, n = int(v[0]), int(v[1]), int(v[2])
    i = 6
    centers = v[i : i + 3 * k].reshape((3, k))
    i += 3 * k
    weights = v[i : i + k * dim].reshape((k, dim))
    i += k * dim
    hx = v[i : i + n]
    i += n
    hy = v[i : i + n * dim].reshape((n, dim))
    return centers, weights, v[3], v[4], v[5] != 0.0, hx, hy


@kernel
def vmp_eval_k(x, dx_dt, centers, weights, kappa, inv_var, periodic, hx, hy, out, with_acc):
    """The VMP at one phase ``x``: ``out`` (3, dim) = y, dy/dt and (``with_acc``) d²y/dt² at
    the phase rate ``dx_dt`` [1/s] (else row 2 is left as it is). ``centers`` (3, K): the
    kernels' centres c and, for the periodic kernels, cos 2πc and sin 2πc (the angle of a
    kernel, 2π(x − c), by the addition theorem: two sines a phase, not two a kernel),
    ``weights`` (K, dim), the knots of h ``hx`` (n,), ``hy`` (n, dim); ``kappa`` the von Mises
    concentration (``periodic``), ``inv_var`` 1/σ² of the Gaussians (open). One pass over the
    kernels; returns the wrapped phase."""
    k_n, dim = weights.shape
    if periodic:
        x = x % 1.0
        cx, sx = math.cos(_TWO_PI * x), math.sin(_TWO_PI * x)
    else:
        x = min(max(x, 0.0), 1.0)
        cx = sx = 0.0
    w2 = _TWO_PI * kappa
    f = np.zeros(dim)
    df = np.zeros(dim)
    d2f = np.zeros(dim)
    s = 0.0
    ds = 0.0
    d2s = 0.0
    for k in range(k_n):
        d = x - centers[0, k]
        if periodic:
            cos_a = cx * centers[1, k] + sx * centers[2, k]  # cos 2π(x − c)
            sin_a = sx * centers[1, k] - cx * centers[2, k]  # sin 2π(x − c)
            psi = math.exp(kappa * (cos_a - 1.0))
            dpsi = psi * (-w2 * sin_a)
            if with_acc:
                d2psi = psi * ((w2 * sin_a) ** 2 - _TWO_PI * w2 * cos_a)
            else:
                d2psi = 0.0
        else:
            psi = math.exp((-0.5 * inv_var) * d * d)
            dpsi = psi * (-inv_var * d)
            d2psi = psi * (inv_var * inv_var * d * d - inv_var)
        s += psi
        ds += dpsi
        d2s += d2psi
        for j in range(dim):
            wkj = weights[k, j]
            f[j] += psi * wkj
            df[j] += dpsi * wkj
            d2f[j] += d2psi * wkj
    # h: piecewise linear through the knots (bisect_right, then the segment's index).
    n = hx.shape[0]
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        if x < hx[mid]:
            hi = mid
        else:
            lo = mid + 1
    i = min(max(lo - 1, 0), n - 2)
    width, dx = hx[i + 1] - hx[i], x - hx[i]
    rate2 = dx_dt * dx_dt
    for j in range(dim):
        fj = f[j] / s
        dfj = (df[j] - fj * ds) / s
        slope = (hy[i + 1, j] - hy[i, j]) / width
        out[0, j] = hy[i, j] + slope * dx + fj
        out[1, j] = (slope + dfj) * dx_dt
        if with_acc:
            out[2, j] = (d2f[j] - 2.0 * dfj * ds - fj * d2s) / s * rate2
    return x


@dataclass
class VMP:
    """A VMP over ``dim`` dimensions.

    n_kernels: number of Gaussian kernels of f.
    periodic: von Mises kernels (f periodic in x) instead of Gaussians on [0, 1].
    width: kernel width relative to the spacing of the centres (1 = neighbours overlap at ~60 %).
    ridge: Tikhonov regularisation of the weight fit.
    """

    dim: int
    n_kernels: int = 30
    periodic: bool = False
    width: float = 1.0
    ridge: float = 1e-8
    centers: np.ndarray = field(init=False)  # (K,)
    weights: np.ndarray = field(init=False)  # (K, dim)
    # Elementary trajectory: knots (x, h(x)) sorted by x; start and goal at x = 0 and 1.
    h_x: np.ndarray = field(init=False)  # (n,)
    h_y: np.ndarray = field(init=False)  # (n, dim)

    def __post_init__(self) -> None:
        if self.dim < 1 or self.n_kernels < 2:
            raise ConfigError(
                f"VMP needs dim >= 1 and n_kernels >= 2, got {self.dim}, {self.n_kernels}"
            )
        # width = 0 divides by zero and NaN would silently give NaN trajectories.
        if not (np.isfinite(self.width) and self.width > 0 and self.ridge >= 0):
            raise ConfigError(
                f"VMP needs finite width > 0 and ridge >= 0, got {self.width}, {self.ridge}"
            )
        k = self.n_kernels
        self.centers = np.arange(k) / k if self.periodic else np.linspace(0.0, 1.0, k)
        spacing = 1.0 / k if self.periodic else 1.0 / (k - 1)
        sigma = self.width * spacing
        # von Mises concentration with the same local width as a Gaussian of std sigma.
        self._kappa = 1.0 / (2.0 * np.pi * sigma) ** 2
        self._inv_var = 1.0 / sigma**2
        self.weights = np.zeros((k, self.dim))
        self.h_x = np.array([0.0, 1.0])
        self.h_y = np.zeros((2, self.dim))
        self._h_version = 0  # counts in-place changes of h_y (for kernel_args)

    # -- kernels -------------------------------------------------------------------------------

    def _raw_psi(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Offsets from the centres, raw kernels and their x-derivatives, each (N, K)."""
        d = x[:, None] - self.centers[None, :]
        if self.periodic:
            a = 2.0 * np.pi * d
            psi = np.exp(self._kappa * (np.cos(a) - 1.0))
            dpsi = psi * (-self._kappa * 2.0 * np.pi * np.sin(a))
        else:
            psi = np.exp(-0.5 * self._inv_var * d * d)
            dpsi = psi * (-self._inv_var * d)
        return d, psi, dpsi

    def _psi(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised kernel activations and their x-derivatives, both (N, K)."""
        _, psi, dpsi = self._raw_psi(x)
        s = psi.sum(axis=1, keepdims=True)
        ds = dpsi.sum(axis=1, keepdims=True)
        phi = psi / s
        dphi = (dpsi * s - psi * ds) / (s * s)
        return phi, dphi

    def _wrap(self, x: np.ndarray | float) -> np.ndarray:
        x = np.atleast_1d(np.asarray(x, dtype=float))
        return np.mod(x, 1.0) if self.periodic else np.clip(x, 0.0, 1.0)

    # -- elementary trajectory -----------------------------------------------------------------

    def _h(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h(x) (N, dim) and dh/dx (N, dim), piecewise linear through the knots."""
        idx = np.clip(np.searchsorted(self.h_x, x, side="right") - 1, 0, len(self.h_x) - 2)
        x0, x1 = self.h_x[idx], self.h_x[idx + 1]
        slope = (self.h_y[idx + 1] - self.h_y[idx]) / (x1 - x0)[:, None]
        return self.h_y[idx] + slope * (x - x0)[:, None], slope

    # -- learning ------------------------------------------------------------------------------

    def fit(self, x: np.ndarray, y: np.ndarray) -> VMP:
        """Learn from a demonstration: phases ``x`` (N,) in [0, 1], positions ``y`` (N, dim).

        The start and goal of h are the demonstration's first and last points (for a periodic
        VMP both are its first point); f is fitted by regularised least squares to y − h.
        """
        x = self._wrap(x)
        y = np.asarray(y, dtype=float).reshape(len(x), self.dim)
        start = y[0]
        goal = y[0] if self.periodic else y[-1]
        self.h_x = np.array([0.0, 1.0])
        self.h_y = np.stack([start, goal])
        h, _ = self._h(x)
        phi, _ = self._psi(x)
        A = phi.T @ phi + self.ridge * np.eye(self.n_kernels)
        self.weights = np.linalg.solve(A, phi.T @ (y - h))
        return self

    def insert_via_point(self, x_v: float, y_v: np.ndarray) -> None:
        """Make the trajectory pass exactly through ``y_v`` (dim,) at phase ``x_v``.

        At x = 0 or 1 this moves the start or the goal; for a periodic VMP both ends stay equal.
        """
        x_v = float(self._wrap(x_v)[0])
        y_v = np.asarray(y_v, dtype=float).reshape(self.dim)
        f_v = self._f(np.array([x_v]))[0][0]
        target = y_v - f_v
        ends = (0.0, 1.0) if self.periodic and x_v in (0.0, 1.0) else ()
        self._h_version += 1
        for x_end in ends:
            self.h_y[np.searchsorted(self.h_x, x_end)] = target
        if ends:
            return
        i = int(np.searchsorted(self.h_x, x_v))
        if i < len(self.h_x) and np.isclose(self.h_x[i], x_v):
            self.h_y[i] = target
        else:
            self.h_x = np.insert(self.h_x, i, x_v)
            self.h_y = np.insert(self.h_y, i, target, axis=0)

    def translate(self, offset: np.ndarray) -> None:
        """Move the whole motion by ``offset`` (dim,): the anchor translation of the paper."""
        self.h_y = self.h_y + np.asarray(offset, dtype=float).reshape(1, self.dim)

    # -- evaluation ----------------------------------------------------------------------------

    def _f(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi, dphi = self._psi(x)
        return phi @ self.weights, dphi @ self.weights

    def position(self, x: np.ndarray | float) -> np.ndarray:
        """y(x), shape (N, dim) for N phases (N = 1 for a scalar)."""
        xw = self._wrap(x)
        return self._h(xw)[0] + self._f(xw)[0]

    def velocity(self, x: np.ndarray | float, dx_dt: float) -> np.ndarray:
        """dy/dt = (dh/dx + df/dx)·dx/dt, shape (N, dim); ``dx_dt`` in [1/s]."""
        xw = self._wrap(x)
        return (self._h(xw)[1] + self._f(xw)[1]) * dx_dt

    def _d2psi(self, d: np.ndarray, psi: np.ndarray) -> np.ndarray:
        """Second x-derivatives of the raw kernels ``psi`` at offsets ``d`` from their centres."""
        if self.periodic:
            a = (2.0 * np.pi) * d
            w = 2.0 * np.pi * self._kappa
            return psi * ((w * np.sin(a)) ** 2 - (2.0 * np.pi) * w * np.cos(a))
        return psi * (self._inv_var**2 * d * d - self._inv_var)

    def acceleration(self, x: np.ndarray | float, dx_dt: float) -> np.ndarray:
        """d²y/dt² = d²f/dx²·(dx/dt)² at a constant phase rate, shape (N, dim)."""
        d, psi, dpsi = self._raw_psi(self._wrap(x))
        d2psi = self._d2psi(d, psi)
        s = psi.sum(axis=1, keepdims=True)
        ds = dpsi.sum(axis=1, keepdims=True)
        d2s = d2psi.sum(axis=1, keepdims=True)
        f = psi @ self.weights / s
        df = (dpsi @ self.weights - f * ds) / s
        d2f = (d2psi @ self.weights - 2.0 * df * ds - f * d2s) / s
        return d2f * dx_dt**2

    def kernel_args(self) -> tuple:
        """The arguments of :func:`vmp_eval_k` after the phase and its rate: the arrays of this
        VMP (C-contiguous float64; the centres with their cosines and sines), its widths and
        whether it is periodic."""
        c = self.__dict__.get("_kargs")
        if (
            c is not None
            and c[0] is self.weights
            and c[1] is self.h_x
            and c[2] is self.h_y
            and c[3] == self._h_version
            and c[4] is self.centers
        ):
            return c[5]
        c = np.asarray(self.centers, dtype=float)
        args = (
            np.ascontiguousarray([c, np.cos(_TWO_PI * c), np.sin(_TWO_PI * c)]),
            np.ascontiguousarray(self.weights, dtype=float),
            float(self._kappa),
            float(self._inv_var),
            bool(self.periodic),
            np.ascontiguousarray(self.h_x, dtype=float),
            np.ascontiguousarray(self.h_y, dtype=float),
        )
        self._kargs = (self.weights, self.h_x, self.h_y, self._h_version, self.centers, args)
        return args

    def packed(self) -> np.ndarray:
        """:meth:`kernel_args` in one float64 array, for the controller's tick
        (:func:`vmp_unpack_k` takes it apart without copies): (K, dim, n knots, κ, 1/σ²,
        periodic, the centres with their cosines and sines (3, K), the weights (K, dim), the
        knots' x (n) and y (n, dim)); rebuilt when :meth:`kernel_args` is."""
        args = self.kernel_args()
        c = self.__dict__.get("_packed")
        if c is not None and c[0] is args:
            return c[1]
        centers, weights, kappa, inv_var, periodic, hx, hy = args
        k, dim = weights.shape
        head = [k, dim, len(hx), kappa, inv_var, 1.0 if periodic else 0.0]
        v = np.concatenate([head, centers.ravel(), weights.ravel(), hx, hy.ravel()])
        self._packed = (args, v)
        return v

    def evaluate(self, x: float, dx_dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(y (dim,), dy/dt (dim,))`` at one phase: the 1 kHz path, kernels computed once."""
        out = np.zeros((3, self.dim))
        vmp_eval_k(float(x), float(dx_dt), *self.kernel_args(), out, False)
        return out[0], out[1]

    def evaluate_with_acceleration(
        self, x: float, dx_dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(y, dy/dt, d²y/dt²)``, each (dim,), at one phase and a constant phase rate."""
        out = np.zeros((3, self.dim))
        vmp_eval_k(float(x), float(dx_dt), *self.kernel_args(), out, True)
        return out[0], out[1], out[2]
