"""The paper's linear adaptation laws for every adaptable parameter.

adaptive mode:  K(t) = max(K(t₀) − α(t − t₀), 0)
recovery mode:  K(t) = min(K(t₀) + β(t − t₀), K_max)

All parameters (impedance K_c, D_c, M_c and the PID gains) follow these laws with rates chosen so
that each goes from max to 0 in ``drop_s`` and from 0 to max in ``recover_s``. Since all share
these times they share one normalised factor s(t) ∈ [0, 1]: parameter p(t) = floor_p + (p_max −
floor_p)·s(t). ``normal`` mode holds s = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.errors import ConfigError
from common.messages import MODES  # the wire's modes: the supervisor's and the controller's


@dataclass
class AdaptationLaw:
    """The normalised adaptation factor s(t) and its mode switches.

    drop_s: time for s to fall from 1 to 0 in adaptive mode [s] (α = 1 / drop_s).
    recover_s: time for s to rise from 0 to 1 in recovery mode [s] (β = 1 / recover_s).
    """

    drop_s: float = 0.25
    recover_s: float = 3.0
    mode: str = "normal"
    scale: float = 1.0
    _t0: float = 0.0
    _s0: float = 1.0

    def __post_init__(self) -> None:
        if not (self.drop_s > 0 and self.recover_s > 0):
            raise ConfigError(
                f"adaptation times must be > 0 s, got drop_s={self.drop_s}, "
                f"recover_s={self.recover_s}"
            )
        if self.mode not in MODES:
            raise ConfigError(f"mode {self.mode!r} is not allowed; allowed: {', '.join(MODES)}")

    def set_mode(self, mode: str, t_s: float) -> None:
        """Switch to ``mode`` at time ``t_s`` [s]; the ramp starts from the current value."""
        if mode not in MODES:
            raise ConfigError(f"mode {mode!r} is not allowed; allowed: {', '.join(MODES)}")
        if mode == self.mode:
            return
        self.update(t_s)
        self.mode, self._t0, self._s0 = mode, t_s, self.scale
        if mode == "normal":
            self.scale = 1.0

    def update(self, t_s: float) -> float:
        """s(t_s) under the current mode."""
        dt = max(t_s - self._t0, 0.0)
        if self.mode == "adaptive":
            self.scale = max(self._s0 - dt / self.drop_s, 0.0)
        elif self.mode == "recovery":
            self.scale = min(self._s0 + dt / self.recover_s, 1.0)
        else:
            self.scale = 1.0
        return self.scale

    @property
    def at_max(self) -> bool:
        """All parameters are back at their maximum."""
        return self.scale >= 1.0


def scaled(p_max: float, scale: float, floor: float = 0.0) -> float:
    """A parameter at adaptation factor ``scale``: floor + (p_max − floor)·scale."""
    return floor + (p_max - floor) * scale


def adaptation_scales(
    kind: str, law: AdaptationLaw, t_s: float, compliant_fraction: float
) -> tuple[float, float]:
    """(impedance factor, velocity-source factor) of controller ``kind`` at ``t_s`` [s].

    ``adaptive``: both s(t) of ``law``; ``fixed_stiff``: 1, 1 (modes ignored);
    ``fixed_compliant``: the impedance at ``compliant_fraction``, the sources at full gain.
    """
    if kind == "fixed_stiff":
        return 1.0, 1.0
    if kind == "fixed_compliant":
        return compliant_fraction, 1.0
    s = law.update(t_s)
    return s, s
