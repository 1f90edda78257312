"""Service processes for system tests: started as ``python -m MODULE ARGS`` with their output
captured, ended with SIGINT (then killed) and their output returned."""

from __future__ import annotations

import signal
import subprocess
import sys

from common.process import die_with_parent
from tests.support.paths import REPO


def start(argv: list[str], env: dict, module: str = "services") -> subprocess.Popen:
    """``python -m module *argv`` from the repository's root, stdout and stderr in one pipe; it
    dies with this process."""
    return subprocess.Popen(
        [sys.executable, "-m", module, *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        env=env,
        cwd=REPO,
        preexec_fn=die_with_parent,
    )


def end(proc: subprocess.Popen, timeout_s: float = 10.0) -> str:
    """SIGINT, then SIGKILL after ``timeout_s``; the process's whole output."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stdout.read() if proc.stdout else ""
