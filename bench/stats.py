"""What every bench reports: percentiles of timed samples and how loaded the machine was."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def percentiles_us(samples_ns: list[int] | np.ndarray) -> dict[str, float]:
    """p50 / p99 / max [µs] and the count of samples given in [ns] (nearest-rank percentiles)."""
    a = np.sort(np.asarray(samples_ns, dtype=float)) / 1e3
    n = a.size
    if n == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan"), "n": 0}
    return {
        "p50_us": float(a[n // 2]),
        "p99_us": float(a[min(n - 1, int(n * 0.99))]),
        "max_us": float(a[-1]),
        "n": n,
    }


def load_average() -> str:
    """The 1 / 5 / 15 min load averages, printed with every table to judge the noise."""
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())


def _stat_s() -> tuple[float, float]:
    """Since boot, all cores summed [s]: the time processes of the machine spent busy, and the
    time the hypervisor ran something else while this machine's CPUs wanted to run (steal)."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    user, nice, system, _idle, _iowait, irq, softirq, steal = fields[:8]
    tck = os.sysconf("SC_CLK_TCK")
    return (user + nice + system + irq + softirq) / tck, steal / tck


def _own_s() -> float:
    """CPU time of this process and of its waited-for children [s]."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class OtherLoad:
    """How much of the machine other processes used while a bench ran.

    ``start()`` before the bench, ``share()`` after it (when every child has been waited for):
    CPU time of everything but this process and its children, as a share of all cores over the
    elapsed time; ``steal_share()``: the share of all cores the hypervisor gave to others (a VM
    on a busy host: the bench's own processes ran slower for it). Load averages lag by minutes;
    this covers exactly the measured interval.
    """

    def start(self) -> OtherLoad:
        self._t0, self._own0 = time.monotonic(), _own_s()
        self._busy0, self._steal0 = _stat_s()
        return self

    def _cores_s(self) -> float:
        return (time.monotonic() - self._t0) * (os.cpu_count() or 1)

    def share(self) -> float:
        """Share of all cores [0, 1] used by other processes since ``start()``."""
        others = (_stat_s()[0] - self._busy0) - (_own_s() - self._own0)
        return max(0.0, others) / self._cores_s()

    def steal_share(self) -> float:
        """Share of all cores [0, 1] stolen by the hypervisor since ``start()``."""
        return max(0.0, _stat_s()[1] - self._steal0) / self._cores_s()

    def text(self) -> str:
        """One line for the bench's output."""
        return (
            f"other processes used {self.share():.0%} of {os.cpu_count()} cores during the run, "
            f"the hypervisor took {self.steal_share():.0%} (steal)"
        )


def machine_probe(steps: int = 2000, trips: int = 500) -> dict[str, float]:
    """How fast this machine is right now, for the rows of a long bench: the thread CPU time of
    one ``mj_step`` of the flat scenario's world from its initial state [µs, p50] and a pipe
    round trip between two processes on two CPUs (one if there is one) [µs, p50]. A VM's speed
    can change between two runs of one bench; these tell when it did."""
    import mujoco

    from bench.bench_transport import pingpong_ns
    from common.scenario import load_scenario
    from services.sim.world import build_world

    world = build_world(load_scenario(ROOT / "deploy" / "scenarios" / "flat.toml"))
    m, d = world.model, world.data
    took = np.empty(steps, dtype=np.int64)
    for i in range(steps):
        t0 = time.thread_time_ns()
        mujoco.mj_step(m, d)
        took[i] = time.thread_time_ns() - t0
    cpus = sorted(os.sched_getaffinity(0))
    wake = pingpong_ns(trips, (cpus[0], cpus[-1]))
    return {
        "mj_step_us": round(float(np.median(took)) / 1e3, 2),
        "wake_us": round(float(np.median(wake)) / 1e3, 1),
    }
