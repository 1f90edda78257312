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

import bisect
from dataclasses import dataclass, field

import numpy as np

from common.errors import ConfigError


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
        self._h_version = 0  # counts in-place changes of h_y (the lists of _h_lists)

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

    def _kernels_at(self, x: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """The wrapped phase, the offsets from the centres (K,), and the raw kernels and their
        x-derivatives (K,) at one phase (rows 0 and 1 of one (2, K) buffer, overwritten by
        the next call)."""
        d, a, c, sn, kernels = self._buffers()
        psi, dpsi = kernels
        k = self._constants()
        if self.periodic:
            x = float(x) % 1.0
            k[0][()] = x  # numpy ufuncs take a 0-d array faster than a Python float
            np.subtract(k[0], self.centers, out=d)
            np.multiply(d, k[1], out=a)  # 2π·d
            np.cos(a, out=c)  # psi = exp(κ (cos a − 1)), as in _raw_psi, without temporaries
            np.subtract(c, k[2], out=c)
            np.multiply(c, k[3], out=c)
            np.exp(c, out=psi)
            np.sin(a, out=sn)
            np.multiply(sn, k[4], out=sn)  # (−2πκ)·sin a
            np.multiply(psi, sn, out=dpsi)
        else:
            x = min(max(float(x), 0.0), 1.0)
            np.subtract(x, self.centers, out=d)
            psi[:] = np.exp((-0.5 * self._inv_var) * d * d)
            dpsi[:] = psi * (-self._inv_var * d)
        return x, d, psi, dpsi

    def _buffers(self) -> tuple[np.ndarray, ...]:
        """Scratch arrays of the single-phase path: d, a, cos, sin (K,) and the kernels (2, K)."""
        buffers = self.__dict__.get("_scratch")
        if buffers is None or buffers[0].shape != self.centers.shape:
            k = self.centers.shape[0]
            buffers = (*np.empty((4, k)), np.empty((2, k)))
            self._scratch = buffers
        return buffers

    def _constants(self) -> tuple[np.ndarray, ...]:
        """0-d arrays of the single-phase path: the phase, 2π, 1, κ, −2πκ."""
        k = self.__dict__.get("_consts")
        if k is None or k[3] != self._kappa:
            k = tuple(
                np.array(v)
                for v in (0.0, 2.0 * np.pi, 1.0, self._kappa, -2.0 * np.pi * self._kappa)
            )
            self._consts = k
        return k

    def _h_lists(self) -> tuple[list[float], list[list[float]]]:
        """The knots of h as Python lists, rebuilt when ``h_x`` or ``h_y`` was replaced or
        changed (:meth:`insert_via_point`, :meth:`translate`, :meth:`fit`)."""
        c = self.__dict__.get("_h_cache")
        if c is None or c[0] is not self.h_x or c[1] is not self.h_y or c[2] != self._h_version:
            c = (self.h_x, self.h_y, self._h_version, self.h_x.tolist(), self.h_y.tolist())
            self._h_cache = c
        return c[3], c[4]

    def _at(self, x: float, psi: np.ndarray, dpsi: np.ndarray, dx_dt: float) -> tuple:
        """(y, dy/dt) (dim,) from the kernels at ``x``, and f, df/dx (dim) and the kernels'
        sums S, dS/dx that the acceleration reuses."""
        if psi.base is not None and psi.base is dpsi.base:  # rows of one buffer: one reduce
            s, ds = np.add.reduce(psi.base, 1).tolist()  # each row as np.add.reduce(row)
        else:
            s, ds = float(np.add.reduce(psi)), float(np.add.reduce(dpsi))
        # The dim-sized rest in Python floats (numpy's per-call cost exceeds the arithmetic
        # there; the same operations in the same order, so the same result to the bit).
        f = [fw / s for fw in psi.dot(self.weights).tolist()]
        df = [(dw - fj * ds) / s for dw, fj in zip(dpsi.dot(self.weights).tolist(), f, strict=True)]
        # h: piecewise linear through the few knots.
        hx, hy = self._h_lists()
        i = min(max(bisect.bisect_right(hx, x) - 1, 0), len(hx) - 2)
        y0, y1 = hy[i], hy[i + 1]
        width, dx = hx[i + 1] - hx[i], x - hx[i]
        slope = [(b - a) / width for a, b in zip(y0, y1, strict=True)]
        y = [a + k * dx + fj for a, k, fj in zip(y0, slope, f, strict=True)]
        dy = [(k + dfj) * dx_dt for k, dfj in zip(slope, df, strict=True)]
        return np.array(y), np.array(dy), f, df, s, ds

    def evaluate(self, x: float, dx_dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(y (dim,), dy/dt (dim,))`` at one phase: the 1 kHz path, kernels computed once."""
        x, _, psi, dpsi = self._kernels_at(x)
        y, dy, *_ = self._at(x, psi, dpsi, dx_dt)
        return y, dy

    def evaluate_with_acceleration(
        self, x: float, dx_dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(y, dy/dt, d²y/dt²)``, each (dim,), at one phase and a constant phase rate."""
        x, d, psi, dpsi = self._kernels_at(x)
        y, dy, f, df, s, ds = self._at(x, psi, dpsi, dx_dt)
        d2psi = self._d2psi(d, psi)
        d2s = float(np.add.reduce(d2psi))
        rate2 = dx_dt * dx_dt
        ddy = [
            (d2w - 2.0 * dfj * ds - fj * d2s) / s * rate2
            for d2w, dfj, fj in zip((d2psi @ self.weights).tolist(), df, f, strict=True)
        ]
        return y, dy, np.array(ddy)
