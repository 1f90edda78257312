"""The bridge's configuration: :class:`SimServiceConfig`, the ``[sim]`` table of
``comply.toml``."""

from __future__ import annotations

from dataclasses import dataclass

from common.bridge_log import DEFAULT_EVERY_TICKS
from common.config import check, setting
from common.errors import ConfigError
from common.keys import SERVICES
from common.messages import BATCH_MAX_ROWS


@dataclass(frozen=True)
class SimServiceConfig:
    """Timing of the bridge: the ``[sim]`` table of ``comply.toml``.

    await_services: services whose liveliness the bridge waits for before the first tick.
    start_timeout_s: how long to wait for them [s].
    resend_after_s: lockstep: re-publish the state if no command came for this long [s] (the
        controller answers nothing before it has a task).
    max_stall_s: lockstep: give up the episode after waiting this long for one command [s].
    watchdog_ticks: realtime: hold when the newest command is older than this many ticks.
    first_command_s: realtime with the controller awaited: before the clock starts, wait this
        long at most for the controller's answer to the state of tick 0 [s] (then start
        anyway, holding), so the episode does not begin with ticks the controller could not
        answer yet (its first state costs it more than the others).
    decision_every_ticks: lockstep: at every tick that is a multiple of this, wait for the
        supervisor's ``Status`` of that tick before publishing the next state (the step to it
        runs meanwhile; 0 = never; set it to the predictor's scoring period). Only while the
        supervisor reports it is detecting.
    decision_timeout_s: lockstep: go on without a decision after waiting this long [s].
    log_every_ticks: the bridge's log (``common.bridge_log``) goes out every this many states.
    command_window_s: realtime: after publishing the state of a tick the bridge waits this long
        [s] (a part of the period, at most 0.9 ms: the step needs the rest; 0: not at all)
        before it takes the commands that came and steps, so that the controller's answer to
        that very state is applied at its tick (age 0); an answer that comes later is taken at
        the next tick (age 1).
    command_delay_ticks: lockstep: apply at each tick the command answered to the state this
        many ticks earlier (the bridge holds for the first ones), as a robot whose command path
        lags by that many control periods; the measure of the control law's latency tolerance
        (``docs/bridge.md``). 0: each tick's own command.
    """

    await_services: tuple[str, ...] = setting(("controller",))
    start_timeout_s: float = setting(60.0, gt=0, unit="s")
    resend_after_s: float = setting(0.2, gt=0, le=60, unit="s")
    max_stall_s: float = setting(30.0, gt=0, unit="s")
    watchdog_ticks: int = setting(20, ge=1, le=1000)
    first_command_s: float = setting(30.0, ge=0, unit="s")
    decision_every_ticks: int = setting(0, ge=0, le=100_000)
    decision_timeout_s: float = setting(10.0, gt=0, unit="s")
    log_every_ticks: int = setting(DEFAULT_EVERY_TICKS, ge=1, le=BATCH_MAX_ROWS)
    command_window_s: float = setting(0.0006, ge=0, le=0.0009, unit="s")
    command_delay_ticks: int = setting(0, ge=0, le=1000)

    def __post_init__(self) -> None:
        check(self)
        for name in self.await_services:
            if name not in SERVICES or name == "sim":
                allowed = ", ".join(s for s in SERVICES if s != "sim")
                raise ConfigError(
                    f"await_services: {name!r} is no service the bridge can wait for; "
                    f"allowed: {allowed}"
                )
