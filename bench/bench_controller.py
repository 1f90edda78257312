"""Controller compute bench: what one tick of the adaptive force-impedance controller costs.

Run: ``.venv/bin/python -m bench.bench_controller [--quick] [--ticks N]``.

The controller (``ForceImpedanceController.step``: VMP, the force / direction / torque PIDs,
the friction regression, the impedance law, Pinocchio's kinematics and dynamics, the null-space
posture term) runs in closed loop with the simulated robot in this process, wiping the surface
of ``deploy/scenarios/<surface>.toml``; only ``step`` is timed, the sim tick is not. Rows, in
one run, interleaved in blocks of ticks so that a change in the machine's load hits each alike:

  <surface> normal     full stiffness, wiping
  <surface> adaptive   the stiffness ramping down and held compliant (the mode switches at the
                       block's start, as a ``mode`` message would)
  <surface> recovery   the stiffness ramping back up

and ``TorqueGuard.apply`` (the clamps and NaN guard the service runs after ``step``) on flat.
Surfaces: flat and wave (the most contact geometry). The garbage collector is off while timing.

``--against REF`` (a git commit, branch or tag) times the controller of REF side by side with
the working tree's on the same states: REF's ``services/controller/*.py`` and
``common/spatial.py`` are loaded from ``git archive`` as a separate package (the rest of the
tree is shared), a second controller of that code steps on every state the current one steps on
(which of the two goes first alternates every tick), and each row gets the ratio current / REF.
It also reports whether the two produced the same torques to the bit on every tick: a speed-up
meant to change nothing must say ``identical``. The sim is driven by the current controller.

``--config TOML`` runs the current tree's controller with that control-law config
(``comply controller --config``) instead of the defaults; REF's keeps its defaults. With
``--against HEAD`` that times an option against the default on the same states (e.g. the
pattern's feed-forward, ``docs/controller.md``), and the torques then differ by design.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import io
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.stats import OtherLoad, load_average, percentiles_us
from common import messages
from common.config import load_toml
from common.robot import RobotModel
from common.scenario import load_scenario
from services.controller.force_impedance import (
    ControllerConfig,
    ForceImpedanceController,
    task_spec_from_message,
)
from services.controller.safety import TorqueGuard
from services.sim.bridge import SimRobot
from services.supervisor.task import task_message

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
WARMUP_TICKS = 3000  # settle, approach and start wiping before timing
BLOCK_TICKS = 500
MODES = messages.MODES  # a row per mode


REPO = Path(__file__).resolve().parent.parent
BASELINE_PACKAGE = "_comply_baseline_controller"


def load_baseline(ref: str, into: Path):
    """The controller modules of git ``ref`` as a package under ``into``; returns its
    ``force_impedance`` and ``safety`` modules. Raises SystemExit naming the ref if git cannot
    give them."""
    paths = ["services/controller", "common/spatial.py"]
    try:
        blob = subprocess.run(
            ["git", "-C", str(REPO), "archive", "--format=tar", ref, *paths],
            check=True,
            capture_output=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        err = getattr(exc, "stderr", b"") or b""
        why = err.decode().strip() or exc
        raise SystemExit(f"--against {ref!r}: git archive failed: {why}") from None
    pkg = into / BASELINE_PACKAGE
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        for member in tar.getmembers():
            if member.isfile() and member.name.endswith(".py"):
                text = tar.extractfile(member).read().decode()
                # The baseline's own modules import each other from the package.
                text = re.sub(
                    r"from (services\.controller|common\.spatial)(\.\w+)? import",
                    lambda m: (
                        f"from {BASELINE_PACKAGE}"
                        + (m.group(2) or (".spatial" if m.group(1) == "common.spatial" else ""))
                        + " import"
                    ),
                    text,
                )
                (pkg / Path(member.name).name).write_text(text)
    sys.path.insert(0, str(into))
    for name in [m for m in sys.modules if m.split(".")[0] == BASELINE_PACKAGE]:
        del sys.modules[name]  # a baseline loaded before, from another ref
    fi = importlib.import_module(f"{BASELINE_PACKAGE}.force_impedance")
    safety = importlib.import_module(f"{BASELINE_PACKAGE}.safety")
    return fi, safety


@dataclass
class _Lane:
    """One controller and its guard with their timings; ``--against`` runs two lanes."""

    controller: object
    guard: object
    samples: dict[str, list[int]] = field(default_factory=lambda: {m: [] for m in MODES})
    guard_ns: list[int] = field(default_factory=list)


@dataclass
class _World:
    surface: str
    sim: SimRobot
    model: RobotModel
    lanes: list[_Lane]  # the current tree's first, REF's after it (``--against``)
    identical: bool = True
    ticks: int = 0

    @property
    def controller(self) -> ForceImpedanceController:
        return self.lanes[0].controller

    def set_mode(self, mode: str) -> None:
        t = self.sim.state().t_sim
        for lane in self.lanes:
            lane.controller.set_mode(mode, t)

    def tick(self, timed: str | None) -> None:
        state = self.sim.state()
        gravity = self.model.gravity(state.q)  # the guard's fallback, outside the timing
        self.ticks += 1
        order = self.lanes if self.ticks % 2 else self.lanes[::-1]
        taus = {}
        for lane in order:
            t0 = time.perf_counter_ns()
            out = lane.controller.step(state.t_sim, state.q, state.dq, state.wrench_tool)
            t1 = time.perf_counter_ns()
            tau = lane.guard.apply(out.tau, fallback=gravity)
            t2 = time.perf_counter_ns()
            if timed is not None:
                lane.samples[timed].append(t1 - t0)
                lane.guard_ns.append(t2 - t1)
            taus[id(lane)] = np.concatenate([out.tau, tau])
        first = taus[id(self.lanes[0])]
        self.identical &= all(np.array_equal(first, t) for t in taus.values())
        self.sim.step(first[7:])


def _world(surface: str, baseline=None, config: ControllerConfig | None = None) -> _World:
    scenario = load_scenario(SCENARIOS / f"{surface}.toml")
    sim = SimRobot(scenario)
    model = RobotModel()
    task = task_spec_from_message(task_message(scenario, 0))
    modules = [(ForceImpedanceController, config or ControllerConfig(), TorqueGuard)]
    if baseline is not None:
        fi, safety = baseline
        modules.append((fi.ForceImpedanceController, fi.ControllerConfig(), safety.TorqueGuard))
    # One model for both lanes: every step recomputes Pinocchio's data from its own q first.
    lanes = [
        _Lane(
            ctl(model, task, cfg, kind="adaptive", dt_s=sim.dt_s),
            guard(model.limits.tau_max, model.limits.dtau_max, sim.dt_s),
        )
        for ctl, cfg, guard in modules
    ]
    return _World(surface, sim, model, lanes)


def run(
    ticks: int,
    surfaces: tuple[str, ...] = ("flat", "wave"),
    baseline=None,
    config: ControllerConfig | None = None,
) -> dict:
    worlds = [_world(s, baseline, config) for s in surfaces]
    for w in worlds:
        for _ in range(WARMUP_TICKS):
            w.tick(None)
    per_row = ticks // (len(MODES) * BLOCK_TICKS)
    gc.disable()
    try:
        for _ in range(max(per_row, 1)):
            for w in worlds:
                for mode in MODES:
                    w.set_mode(mode)
                    for _ in range(BLOCK_TICKS):
                        w.tick(mode)
                # untimed: let recovery finish, then full stiffness for the next "normal" block
                while w.controller.law.scale < 1.0:
                    w.tick(None)
                w.set_mode("normal")
    finally:
        gc.enable()
    rows = {}
    for w in worlds:
        for mode in MODES:
            rows[f"{w.surface} {mode}"] = _row(*(lane.samples[mode] for lane in w.lanes))
    rows["TorqueGuard.apply (flat)"] = _row(*(lane.guard_ns for lane in worlds[0].lanes))
    if baseline is not None:
        rows["identical"] = {w.surface: w.identical for w in worlds}
    return rows


def _row(samples: list[int], baseline: list[int] | None = None) -> dict:
    row = percentiles_us(samples)
    if baseline is not None:
        ref = percentiles_us(baseline)
        row["ref_p50_us"], row["ref_p99_us"] = ref["p50_us"], ref["p99_us"]
        row["ratio_p50"] = row["p50_us"] / ref["p50_us"]
        row["ratio_p99"] = row["p99_us"] / ref["p99_us"]
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a short run, to try the bench")
    p.add_argument("--ticks", type=int, default=None, help="timed ticks per surface")
    p.add_argument(
        "--against",
        metavar="REF",
        default=None,
        help="also time the controller of git REF on the same states, side by side",
    )
    p.add_argument(
        "--config",
        metavar="TOML",
        default=None,
        help="control-law config of the current tree's controller (default: built in)",
    )
    args = p.parse_args()
    config = None if args.config is None else load_toml(ControllerConfig, args.config)
    ticks = args.ticks or (3000 if args.quick else 30000)
    print(f"load average at start: {load_average()}")
    if args.config is not None:
        print(f"current tree's controller with {args.config}")
    with tempfile.TemporaryDirectory() as tmp:
        baseline = load_baseline(args.against, Path(tmp)) if args.against else None
        other = OtherLoad().start()
        rows = run(ticks, baseline=baseline, config=config)
    identical = rows.pop("identical", None)
    if baseline is None:
        print(f"{'row':28s} {'p50':>8s} {'p99':>8s} {'max':>9s} [µs]      n")
        for name, r in rows.items():
            print(
                f"{name:28s} {r['p50_us']:8.1f} {r['p99_us']:8.1f} {r['max_us']:9.1f} {r['n']:10d}"
            )
    else:
        print(f"current tree against {args.against} [µs]; ratio = current / {args.against}")
        print(f"{'row':28s} {'p50':>8s} {'ref p50':>8s} {'ratio':>6s} {'p99':>8s} {'ref p99':>8s}")
        for name, r in rows.items():
            print(
                f"{name:28s} {r['p50_us']:8.1f} {r['ref_p50_us']:8.1f} {r['ratio_p50']:6.2f}"
                f" {r['p99_us']:8.1f} {r['ref_p99_us']:8.1f}"
            )
        for surface, same in identical.items():
            verdict = "identical to the bit on every tick" if same else "DIFFERENT on some tick"
            print(f"torques on {surface}: {verdict}")
    print(other.text())


if __name__ == "__main__":
    main()
