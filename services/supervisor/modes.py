"""The supervisor's mode machine: normal → adaptive → recovery → normal.

- normal → adaptive: the abnormal score crosses the threshold.
- adaptive → recovery: the situation looks normal again — every score of the last ``calm_s``
  had no deficit — after at least ``hold_s`` compliant. If it never looks normal while
  compliant (one model, trained on stiff wiping only, finds every compliant window improbable)
  the machine probes recovery after ``probe_s``: recovery then either succeeds or is cut short
  by a new anomaly. This is how a single model leaves the robot stuck in recovery (paper, Fig.
  5), and a second model trained on that data lets it resume.
- recovery → normal: the controller reports its parameters back at max (stiffness scale 1)
  and the sponge presses on the surface again (``contact_force_n``, in every score for
  ``contact_s``). A tool that a drag threw off the surface comes back at full stiffness at the
  controller's approach speed; that approach is not stiff wiping, and the model of stiff wiping
  would find it abnormal. One score is not enough evidence of contact: a tool braking in free
  air shows its inertia on the wrist sensor (1 N in one 33-ms sample can end a recovery in the
  air), a surface pressed on keeps showing the force.
- recovery → adaptive: a new anomaly during recovery (unless ``interrupt_recovery`` is off, as
  when ``comply learn`` collects the data of whole recoveries).

A score describes the controller as it was at its tick (``controller_mode``). One of a controller
that had not applied the machine's mode yet (a mode message still on its way, a predictor lagging
behind) says nothing about that mode: it is judged for anomalies like any other, but it neither
counts as calm nor ends a recovery. Without that, a late score of stiff wiping from before an
adaptive phase would end the recovery that follows at once (a predictor seconds behind, in
realtime). A score that does not report the mode is taken as current.

A supervisor that starts while an episode is already running (a restart) begins in adaptive
(:meth:`ModeMachine.begin`), not normal: it has judged nothing, and only judged scores may make
the robot stiff again, through recovery like after any anomaly.

The abnormal score starts from 0 at every transition, so the evidence that caused one transition
is not counted again for the next. No anomaly is judged before ``ignore_before_s``, nor before
the pattern has run ``ignore_wiping_s`` (the planned approach, the landing and the settling are
not wiping). Pure logic over (time, score, deficit): no Zenoh here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.config import check, setting
from common.errors import ConfigError
from common.messages import MODES
from services.supervisor.abnormal import AbnormalConfig, AbnormalScore

CLOCK_EPS_S = 1e-9
"""Slack of every "for at least this long" [s]: score times are floats, and a score at 10.1 s
comes 0.09999999999999964 s after one at 10.0 s, not 0.1."""


def lasted(since_s: float | None, t_s: float, need_s: float) -> bool:
    """A run that began at ``since_s`` (None: no run) has lasted ``need_s`` by ``t_s``."""
    return since_s is not None and t_s - since_s >= need_s - CLOCK_EPS_S


@dataclass(frozen=True)
class ModeConfig:
    """Timing of the mode machine: the ``[supervisor.modes]`` table.

    hold_s: least time in adaptive before recovery may start [s].
    calm_s: adaptive → recovery once no score had a deficit for this long [s].
    probe_s: adaptive → recovery after this long even if it never looked calm [s].
    full_scale: recovery → normal when the controller's stiffness scale reaches this [-].
    contact_force_n: ... and the measured normal force (the pressing force of the score's
        newest sample) is at least this [N], or half the task's smallest target force if that
        is less (a task that presses lightly); 0: the parameters alone decide.
    contact_s: ... in every score of at least this long [s]: 0.03 s asks for four scores in a
        row every 11 ticks (the default rate), two at 30 Hz; 0: one score is enough.
    ignore_before_s: no detection before this sim time [s]: settling and the approach are
        not wiping, and a window reaches back L·S (0.66 s) — the training data's windows start
        after the evaluation's 2 s warm-up, so they end after 2.66 s.
    ignore_wiping_s: ... nor before this long after the pattern started (the first score with
        a phase > 0, less the phase times the pattern's period) [s]: a controller that planned
        an approach starts wiping later, and the models know the wiping, not the approach.
        2 s: at the default start the same moment as ``ignore_before_s``. Meanwhile a
        compliant arm still recovers (calm, probe); scores without a phase:
        ``ignore_before_s`` alone.
    interrupt_recovery: recovery → adaptive on a new anomaly (the default). False lets every
        recovery run to full stiffness whatever the scores say: ``comply learn`` collects the
        data of whole recoveries that way, which the judged episodes cut short (a model of
        stiff wiping finds a recovery abnormal within a fraction of a second).
    """

    hold_s: float = setting(0.5, ge=0, unit="s")
    calm_s: float = setting(0.3, ge=0, unit="s")
    probe_s: float = setting(2.0, ge=0, unit="s")
    full_scale: float = setting(0.999, gt=0, le=1)
    contact_force_n: float = setting(1.0, ge=0, unit="N")
    contact_s: float = setting(0.03, ge=0, unit="s")
    ignore_before_s: float = setting(3.0, ge=0, unit="s")
    ignore_wiping_s: float = setting(2.0, ge=0, unit="s")
    interrupt_recovery: bool = setting(True)

    def __post_init__(self) -> None:
        check(self)
        if self.probe_s < self.hold_s:
            raise ConfigError(f"probe_s = {self.probe_s}: must be ≥ hold_s = {self.hold_s}")


@dataclass(frozen=True)
class Transition:
    """One mode change: at score time ``t_s`` [s], from → to, and why; ``abnormal_score``:
    the abnormal score it was decided on (A restarts from 0 right after)."""

    t_s: float
    from_mode: str
    to_mode: str
    cause: str
    abnormal_score: float = 0.0


class ModeMachine:
    """Feed it every score with :meth:`step`; it returns a :class:`Transition` or None."""

    def __init__(
        self, modes: ModeConfig, detector: AbnormalConfig, min_target_force_n: float | None = None
    ) -> None:
        """``min_target_force_n``: the task's smallest target force [N], if known."""
        self.config = modes
        self.contact_force_n = modes.contact_force_n
        if min_target_force_n is not None:
            self.contact_force_n = min(self.contact_force_n, 0.5 * max(min_target_force_n, 0.0))
        self.abnormal = AbnormalScore(detector)
        self.mode = "normal"
        self._since_s = 0.0  # time the current mode began
        self._calm_since_s: float | None = None  # start of the current run of no-deficit scores
        self._pressing_since_s: float | None = None  # start of the current run of pressing ones
        self.stale_scores = 0  # scores of a controller in another mode than the machine's
        self.wiping_start_s: float | None = None  # when the pattern started (score time)

    def begin(self, mode: str, t_s: float) -> None:
        """Start in ``mode`` at score time ``t_s`` [s] instead of in normal, with no transition.

        A supervisor that starts while an episode is already running begins ``adaptive``: it has
        judged nothing yet, so the robot stays compliant until judged scores lead it through
        recovery back to normal (``hold_s`` and ``calm_s`` count from ``t_s``).
        """
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not one of {', '.join(MODES)}")
        self.mode = mode
        self._since_s = t_s
        self._calm_since_s = None
        self._pressing_since_s = None
        self.abnormal.reset(t_s)

    def _go(self, to: str, t_s: float, cause: str) -> Transition:
        tr = Transition(t_s, self.mode, to, cause, self.abnormal.value)
        self.mode = to
        self._since_s = t_s
        self._calm_since_s = None
        self.abnormal.reset(t_s)
        return tr

    def force(self, to: str, t_s: float, cause: str) -> Transition | None:
        """An external transition (fail-safe); None if already in ``to``."""
        return None if to == self.mode else self._go(to, t_s, cause)

    def step(
        self,
        t_s: float,
        score: float,
        reference: float,
        stiffness_scale: float,
        pressing_n: float = math.inf,
        controller_mode: str | None = None,
        wiping_s: float | None = None,
    ) -> Transition | None:
        """Judge one score of time ``t_s`` [s] (combined log-likelihood vs ``reference``).

        ``stiffness_scale`` is the controller's adaptation factor at that time (1 = full);
        ``pressing_n`` the force with which the sponge presses on the surface then [N];
        ``controller_mode`` the controller's mode then (None or ``"unknown"``: not reported);
        ``wiping_s`` the score's phase times the pattern's period [s] (None: not reported).
        """
        a = self.abnormal
        if t_s < self.config.ignore_before_s:
            a.reset(t_s)
            return None
        if self.wiping_start_s is None and wiping_s is not None and wiping_s > 0.0:
            self.wiping_start_s = t_s - wiping_s  # the phase's time, exact in normal mode
        early = wiping_s is not None and (
            self.wiping_start_s is None
            or t_s - self.wiping_start_s < self.config.ignore_wiping_s - CLOCK_EPS_S
        )
        if early:  # no anomaly judged yet; a compliant arm still recovers (calm, probe)
            a.reset(t_s)
        else:
            a.update(score, reference, t_s)
        if self.contact_force_n > 0 and not pressing_n >= self.contact_force_n:
            self._pressing_since_s = None
        elif self._pressing_since_s is None:
            self._pressing_since_s = t_s
        stale = controller_mode in MODES and controller_mode != self.mode
        self.stale_scores += stale
        if a.deficit > 0 or stale:
            self._calm_since_s = None
        elif self._calm_since_s is None:
            self._calm_since_s = t_s
        cfg = self.config
        judged = ("normal", "recovery") if cfg.interrupt_recovery else ("normal",)
        if self.mode in judged and a.abnormal:
            return self._go(
                "adaptive", t_s, f"abnormal score {a.value:.3g} < {a.config.threshold:g}"
            )
        if self.mode == "adaptive":
            calm = lasted(self._calm_since_s, t_s, cfg.calm_s)
            if lasted(self._since_s, t_s, cfg.hold_s) and calm:
                return self._go("recovery", t_s, f"normal again for {cfg.calm_s:g} s")
            if lasted(self._since_s, t_s, cfg.probe_s):
                held = t_s - self._since_s
                return self._go("recovery", t_s, f"probing recovery after {held:.1f} s compliant")
        if self.mode == "recovery" and not stale and stiffness_scale >= cfg.full_scale:
            if lasted(self._pressing_since_s, t_s, cfg.contact_s):
                return self._go("normal", t_s, "parameters back at max, in contact")
        return None
