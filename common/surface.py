"""Analytic geometry of the wiping surfaces.

The surface frame S has its origin at the wiping area's centre ``center_m`` (world), its x axis
along world x tilted by the slope angle about world y, and z the surface normal at the centre.
In S the surface is a height profile z = h(x), uniform along y. The sim builds MuJoCo geometry
from it, the evaluation measures path error on it, and scenario points (u, v) in the tangent plane
map to surface points through it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SHAPES = ("flat", "slope", "step", "half_circle", "wave")


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation matrix about y by ``angle_rad``, shape (3, 3)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True)
class SurfaceGeometry:
    """Height profile of one surface.

    shape: one of SHAPES.
    center_world: (3,) the wiping area's centre on the surface [m].
    angle_rad: slope tilt about world y (only ``slope``) [rad].
    step_height_m, radius_m, amplitude_m, wavelength_m: shape parameters [m].
    step_run_m: horizontal length of the step's riser [m], centred on x = 0; the riser rises as
        h·(1 − cos(π(x/run + 1/2)))/2 (tangent to both treads). 0: a vertical riser.
    half_extent_m: half side of the square surface patch [m].
    """

    shape: str
    center_world: tuple[float, float, float]
    angle_rad: float = 0.0
    step_height_m: float = 0.02
    step_run_m: float = 0.08
    radius_m: float = 0.25
    amplitude_m: float = 0.02
    wavelength_m: float = 0.2
    half_extent_m: float = 0.3

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"unknown surface shape {self.shape!r}; allowed: {', '.join(SHAPES)}")

    @classmethod
    def from_scenario(cls, surface) -> SurfaceGeometry:
        """Build from a scenario's ``Surface`` section."""
        return cls(
            shape=surface.shape,
            center_world=tuple(surface.center_m),
            angle_rad=np.deg2rad(surface.angle_deg) if surface.shape == "slope" else 0.0,
            step_height_m=surface.step_height_m,
            step_run_m=surface.step_run_m,
            radius_m=surface.radius_m,
            amplitude_m=surface.amplitude_m,
            wavelength_m=surface.wavelength_m,
        )

    @property
    def R_world_surface(self) -> np.ndarray:
        """Orientation of the surface frame S in world, (3, 3)."""
        # A positive slope angle raises the surface towards +x (rotation by -angle about y).
        return rot_y(-self.angle_rad)

    @property
    def half_extent_x_m(self) -> float:
        """Half length of the surface along its local x [m] (the half-cylinder's half width)."""
        if self.shape == "half_circle":
            return min(self.half_extent_m, 0.999 * self.radius_m)
        return self.half_extent_m

    def height(self, x_m: np.ndarray | float) -> np.ndarray:
        """Height h(x) [m] of the surface in S at local x [m]."""
        x = np.asarray(x_m, dtype=float)
        if self.shape in ("flat", "slope"):
            return np.zeros_like(x)
        if self.shape == "step":
            if self.step_run_m <= 0.0:
                return np.where(x >= 0.0, self.step_height_m, 0.0)
            s = np.clip(x / self.step_run_m + 0.5, 0.0, 1.0)
            return 0.5 * self.step_height_m * (1.0 - np.cos(np.pi * s))
        if self.shape == "half_circle":
            r = self.radius_m
            return r - np.sqrt(np.maximum(r * r - x * x, 0.0))
        return self.amplitude_m * np.sin(2.0 * np.pi * x / self.wavelength_m)

    def profile_x(self, xs: np.ndarray) -> np.ndarray:
        """Sample points (sorted) for a polyline of h(x): ``xs`` (sorted, (K,)) with the points
        inside a rounded riser replaced by 16 equal chords across it, however short it is, and
        a vertical riser given its edge (two points 1 nm apart at x = 0)."""
        if self.shape != "step":
            return xs
        run = self.step_run_m
        if run <= 0.0:
            return np.union1d(xs[xs != 0.0], [-1e-9, 0.0])
        return np.union1d(xs[np.abs(xs) > run / 2 + 1e-9], np.linspace(-run / 2, run / 2, 17))

    def slope(self, x_m: np.ndarray | float) -> np.ndarray:
        """dh/dx at local x (0 on the step's treads and, for a vertical riser, everywhere)."""
        x = np.asarray(x_m, dtype=float)
        if self.shape in ("flat", "slope"):
            return np.zeros_like(x)
        if self.shape == "step":
            run = self.step_run_m
            if run <= 0.0:
                return np.zeros_like(x)
            s = x / run + 0.5
            inside = (s > 0.0) & (s < 1.0)
            return np.where(inside, 0.5 * np.pi * self.step_height_m / run * np.sin(np.pi * s), 0.0)
        if self.shape == "half_circle":
            r = self.radius_m
            return x / np.sqrt(np.maximum(r * r - x * x, 1e-12))
        k = 2.0 * np.pi / self.wavelength_m
        return self.amplitude_m * k * np.cos(k * x)

    def point_world(self, uv: np.ndarray) -> np.ndarray:
        """World points [m] on the surface at tangent-plane offsets ``uv`` (..., 2) → (..., 3)."""
        uv = np.asarray(uv, dtype=float)
        local = np.stack([uv[..., 0], uv[..., 1], self.height(uv[..., 0])], axis=-1)
        return np.asarray(self.center_world) + local @ self.R_world_surface.T

    def task_frame(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tangent frame at offset ``uv`` (2,): ``(point (3,), R_world_task (3, 3))``.

        Columns of R: x along the surface frame's x projected on the tangent plane, y = z × x,
        z the outward normal. The wiping task's frame, and (flipped) the tool's start pose. On the
        step z is the treads' normal also on a rounded riser: the riser is a feature the pattern
        crosses, not the plane it lies in (at its middle it is tilted up to 57° for a 2-cm run).
        """
        if self.shape == "step":
            n = self.R_world_surface[:, 2]
        else:
            n = self.normal_world(uv)
        x = self.R_world_surface[:, 0]
        x = x - n * (x @ n)
        x = x / np.linalg.norm(x)
        return self.point_world(uv), np.column_stack([x, np.cross(n, x), n])

    def normal_world(self, uv: np.ndarray) -> np.ndarray:
        """Unit outward surface normals in world at offsets ``uv`` (..., 2) → (..., 3)."""
        uv = np.asarray(uv, dtype=float)
        s = self.slope(uv[..., 0])
        n_local = np.stack([-s, np.zeros_like(s), np.ones_like(s)], axis=-1)
        n_local /= np.linalg.norm(n_local, axis=-1, keepdims=True)
        return n_local @ self.R_world_surface.T
