"""The supervisor service (so far: the task and the mode, no anomaly detection yet).

Publishes the scenario's ``Task`` when it starts and then at 1 Hz, and answers queries on the
task key with it (a controller that starts late asks instead of waiting for the next repeat);
publishes the mode ``normal`` at 2 Hz: the supervisor is the only writer of ``mode``.
Detection, the mode machine and episodes come with the supervisor issue.
"""

from __future__ import annotations

import argparse
import time

from common.messages import Mode
from common.transport import declare_alive
from services.common_loop import add_common_arguments, start_service
from services.supervisor.task import task_message

TASK_PERIOD_S = 1.0
MODE_PERIOD_S = 0.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply supervisor``."""
    parser.add_argument("--scenario", required=True, help="scenario TOML file")
    add_common_arguments(parser)


def main(args: argparse.Namespace) -> int:
    """Publish task and mode until SIGINT / SIGTERM."""
    started = start_service("supervisor", args)
    if started is None:
        return 2
    log, stop, session, keys, scenario = (
        started.log,
        started.stop,
        started.session,
        started.keys,
        started.scenario,
    )
    pub_task = session.declare_publisher(keys.task)
    pub_mode = session.declare_publisher(keys.mode)
    task_payload = task_message(scenario, 0).encode()

    def answer_task(query) -> None:
        query.reply(keys.task, task_payload)

    queryable = session.declare_queryable(keys.task, answer_task)
    token = declare_alive(session, keys, "supervisor")
    log.info("supervising %r", scenario.name)
    seq_task = seq_mode = 0
    next_task = next_mode = time.monotonic()
    try:
        while not stop:
            now = time.monotonic()
            if now >= next_task:
                pub_task.put(task_message(scenario, seq_task).encode())
                seq_task += 1
                next_task = now + TASK_PERIOD_S
            if now >= next_mode:
                mode = Mode(
                    seq=seq_mode,
                    t_sim=0.0,
                    t_wall=time.time(),
                    mode="normal",
                    effective_tick=0,
                    cause="no anomaly detection yet",
                )
                pub_mode.put(mode.encode())
                seq_mode += 1
                next_mode = now + MODE_PERIOD_S
            time.sleep(0.01)
    finally:
        queryable.undeclare()
        token.undeclare()
        session.close()
    return 0
