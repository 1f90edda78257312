"""The predictor as a real process over Zenoh: scores streaming while models are hot-swapped.

A router (``comply router``) and a predictor (``comply predictor``) run as processes; this test
process publishes synthetic telemetry at about 1 kHz with consecutive ticks, records every score
and talks to the models queryable with the client of ``comply models``.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from common.forcemodel.net import ForceNet, NetConfig
from common.forcemodel.repository import FORMAT, save_model, sha256_of
from common.keys import Keys
from common.messages import Score, Telemetry
from common.transport import alive_services, embedded_config, free_port, open_session, router_config
from comply.models_client import query_models
from services.predictor.requests import ModelsRequest
from tests.support.processes import end, start
from tests.support.synthetic import synthetic_telemetry

pytestmark = pytest.mark.processes
EVERY_TICKS = 20  # 50 Hz
EVERY = 20  # ticks between scores at 50 Hz and 1 kHz telemetry
KEYS = Keys()


def _model(root: Path, name: str, seed: int) -> Path:
    """An untrained small Bi-GRU + MDN: a valid model for the protocol."""
    torch.manual_seed(seed)
    net = ForceNet(NetConfig(hidden=8, layers=1, components=2, window=10))
    net.set_normalisation(torch.randn(100, 6) * 0.05, torch.randn(100, 3) * 2 + 10)
    return save_model(
        root, name, net, sample_period_s=0.005, training={"what": "untrained"}, metrics={}
    )


def _truncated(root: Path) -> Path:
    d = _model(root, "flat", 3)
    blob = (d / "model.safetensors").read_bytes()
    (d / "model.safetensors").write_bytes(blob[: len(blob) // 2])
    return d


def _wrong_shapes(root: Path) -> Path:
    d = _model(root, "flat", 4)
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["architecture"]["hidden"] = 16
    (d / "manifest.json").write_text(json.dumps(manifest))
    return d


def _nan_weight(root: Path) -> Path:
    """A NaN in one weight, the manifest's sha256 fixed: only the finiteness check catches it."""
    d = _model(root, "flat", 5)
    tensors = dict(st_load((d / "model.safetensors").read_bytes()))
    tensors["gru.weight_ih_l0"][0, 0] = math.nan
    blob = st_save(tensors, metadata={"format": FORMAT})
    (d / "model.safetensors").write_bytes(blob)
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["weights"]["sha256"] = sha256_of(blob)
    manifest["weights"]["bytes"] = len(blob)
    (d / "manifest.json").write_text(json.dumps(manifest))
    return d


def _telemetry(tick: int) -> Telemetry:
    t = tick * 1e-3
    v = 0.05 * np.sin(2 * np.pi * t * np.arange(1, 7) / 4.0)
    f = np.array([np.sin(t), np.cos(t), -10.0 + np.sin(3 * t), 0.0, 0.0, 0.0])
    return synthetic_telemetry(tick, v, f, t_wall=time.time())


class Publisher:
    """Synthetic telemetry at about 1 kHz, consecutive ticks; can slip in a malformed payload."""

    def __init__(self, session: zenoh.Session) -> None:
        self.pub = session.declare_publisher(
            KEYS.telemetry, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.tick = 0
        self.inject: list[bytes] = []
        self.injected_at: list[int] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t_next = time.perf_counter()
        while not self._stop.is_set():
            if self.inject:
                self.pub.put(self.inject.pop(0))
                self.injected_at.append(self.tick)
            self.pub.put(_telemetry(self.tick).encode())
            self.tick += 1
            t_next += 1e-3
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)

    def stop(self) -> None:
        self._stop.set()
        self.thread.join()


def _wait(cond, timeout_s: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the process exited:\n{end(proc)}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def test_hot_swap_while_scoring(tmp_path):
    models = tmp_path / "models"
    for name, seed in (("flat", 1), ("flat", 2), ("slope", 3)):  # flat@v1, flat@v2, slope@v1
        _model(models, name, seed)
    # A busy shared machine can stall the predictor for tens of ms; this test is about the
    # swap, so it lets the loop catch up on up to 2 s of telemetry instead of skipping.
    config = tmp_path / "predictor.toml"
    config.write_text("[predictor]\nmax_lag_ticks = 2000\nscore_every_ticks = 100\n")
    port = free_port()
    env = dict(os.environ, COMPLY_ZENOH_CONNECT=f"tcp/127.0.0.1:{port}", PYTHONUNBUFFERED="1")
    env.pop("ZENOH_CONFIG", None)
    procs: list[subprocess.Popen] = []
    session = publisher = None
    payloads: list[bytes] = []
    try:
        procs.append(start(["router", "--listen", env["COMPLY_ZENOH_CONNECT"]], env))
        time.sleep(0.3)
        predictor = start(
            [
                "predictor",
                "--config",
                str(config),
                "--models",
                "flat@v1",
                "--models-dir",
                str(models),
                "--score-every-ticks",
                str(EVERY_TICKS),
            ],
            env,
        )
        procs.append(predictor)
        session = open_session(embedded_config(env["COMPLY_ZENOH_CONNECT"]))
        sub = session.declare_subscriber(
            KEYS.score, lambda s: payloads.append(s.payload.to_bytes())
        )
        _wait(
            lambda: "predictor" in alive_services(session, KEYS), 60, "alive/predictor", predictor
        )
        publisher = Publisher(session)
        publisher.thread.start()
        _wait(lambda: len(payloads) >= 10, 20, "the first scores", predictor)

        def ask(op: str, ref: str | None = None) -> dict:
            reply = query_models(session, KEYS, ModelsRequest(op, ref=ref), timeout_s=20)
            assert reply is not None, f"no reply to {op} {ref}"
            return reply

        swaps = []  # (effective tick, the set from then on)
        r = ask("load", "flat@v2")
        assert r["ok"], r["error"]
        assert [m["ref"] for m in r["models"]] == ["flat@v2"]
        swaps.append((r["effective_tick"], ("flat@v2",)))
        r = ask("load", "slope")
        assert r["ok"], r["error"]
        assert [(m["ref"], m["weight"]) for m in r["models"]] == [
            ("flat@v2", 0.5),
            ("slope@v1", 0.5),
        ]
        assert r["models"][1]["loaded_tick"] == r["effective_tick"]
        assert r["available"] == {"flat": ["v1", "v2"], "slope": ["v1"]}
        swaps.append((r["effective_tick"], ("flat@v2", "slope@v1")))
        n = len(payloads)
        _wait(lambda: len(payloads) >= n + 5, 10, "scores of the two-model set", predictor)
        r = ask("unload", "slope")
        assert r["ok"] and [m["ref"] for m in r["models"]] == ["flat@v2"]
        swaps.append((r["effective_tick"], ("flat@v2",)))

        # The command line, side by side: list (exit 0), unloading what is not served (exit 1).
        cli = [
            subprocess.Popen(
                [sys.executable, "-m", "comply", "models", *argv],
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for argv in (["list", "--json"], ["unload", "ghost"])
        ]

        # Bad files: refused with the problem named, the old set keeps serving.
        for bad, text in (
            (_truncated(models), "truncated"),
            (_wrong_shapes(models), "shape"),
            (_nan_weight(models), "non-finite"),
        ):
            r = ask("load", f"flat@{bad.name}")
            assert not r["ok"] and text in r["error"], r["error"]
            assert [m["ref"] for m in r["models"]] == ["flat@v2"]
        tick_after_bad = publisher.tick

        # Malformed telemetry does not stop scoring.
        good = _telemetry(0).encode()
        publisher.inject += [b"\xc1", good[: len(good) // 2]]
        _wait(lambda: publisher.injected_at and len(publisher.injected_at) == 2, 5, "injection")
        n = len(payloads)
        _wait(lambda: len(payloads) >= n + 10, 10, "scores after the bad telemetry", predictor)

        outs = [p.communicate(timeout=60) for p in cli]
        assert cli[0].returncode == 0, outs[0][1]
        assert [m["ref"] for m in json.loads(outs[0][0])["models"]] == ["flat@v2"]
        assert cli[1].returncode == 1 and "not served" in outs[1][0] + outs[1][1]

        publisher.stop()
        time.sleep(0.3)
        sub.undeclare()
        summary_out = end(predictor)
    finally:
        if publisher is not None and publisher.thread.is_alive():
            publisher.stop()
        for p in reversed(procs):
            end(p)
        if session is not None:
            session.close()

    line = next(x for x in summary_out.splitlines() if x.startswith("PREDICTOR "))
    summary = json.loads(line[len("PREDICTOR ") :])
    scores = [Score.decode(p) for p in payloads]
    ticks = [s.tick for s in scores]
    # Every scheduled tick, in order, none missing, none twice: no hole around any swap.
    missing = sorted(set(range(ticks[0], ticks[-1] + 1, EVERY)) - set(ticks))
    assert ticks == list(range(ticks[0], ticks[-1] + 1, EVERY)), f"{missing} {json.dumps(summary)}"
    assert all(t % EVERY == 0 for t in ticks)
    # Each swap took effect at a scoring tick; before it the old set scored, from it the new.
    expected = [("flat@v1",)] * len(scores)
    for tick, refs in swaps:
        assert tick in ticks
        for i, s in enumerate(scores):
            if s.tick >= tick:
                expected[i] = refs
    assert [s.models for s in scores] == expected
    assert all(s.models == ("flat@v2",) for s in scores if s.tick >= tick_after_bad)
    assert max(ticks) > publisher.injected_at[-1]  # scores after the malformed telemetry
    assert all(np.all(np.isfinite(s.per_model)) for s in scores)
    assert summary["telemetry"]["rejected"] == {"malformed": 1, "truncated": 1}
    assert summary["skipped_behind"] == 0 and summary["nonfinite"] == 0
    assert summary["requests"]["failed"] == 4  # three bad files and the CLI's ghost


def _models_list(port: int) -> subprocess.CompletedProcess:
    env = dict(os.environ, COMPLY_ZENOH_CONNECT=f"tcp/127.0.0.1:{port}")
    env.pop("ZENOH_CONFIG", None)
    env.pop("COMPLY_ZENOH_CREDENTIALS", None)
    return subprocess.run(
        [sys.executable, "-m", "comply", "models", "list", "--timeout", "1"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_models_cli_without_a_router_exits_2():
    proc = _models_list(free_port())  # nobody listens: the client finds no router
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "cannot open a Zenoh session" in proc.stderr
    assert "is the router running?" in proc.stderr


def test_models_cli_without_a_predictor_exits_2():
    port = free_port()
    router = open_session(router_config(f"tcp/127.0.0.1:{port}"))  # a router, no predictor
    try:
        proc = _models_list(port)
    finally:
        router.close()
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "no predictor answered" in proc.stderr


def _vm_hwm_kib(pid: int) -> int:
    """Peak resident memory of a process (``VmHWM`` of /proc/<pid>/status) [KiB]."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmHWM in /proc/{pid}/status")


def test_unsafe_model_files_are_refused_before_they_are_read(tmp_path):
    """A 1 GiB sparse weights file (the manifest has the real size), a version folder linked
    out of the repository and a manifest naming ``../`` weights: each refused with the problem,
    the predictor's peak resident memory grows by less than 50 MiB and the served model keeps
    scoring."""
    models = tmp_path / "models"
    _model(models, "flat", 1)  # flat@v1, served
    huge = _model(models, "flat", 2)  # flat@v2: the weights file grown to 1 GiB
    os.truncate(huge / "model.safetensors", 1 << 30)
    outside = _model(tmp_path / "elsewhere", "flat", 3).parent  # a whole model folder ...
    (outside / "v1").rename(outside / "v3")  # ... named flat@v3, linked into the repository
    manifest = json.loads((outside / "v3" / "manifest.json").read_text())
    (outside / "v3" / "manifest.json").write_text(json.dumps({**manifest, "version": "v3"}))
    (models / "flat" / "v3").symlink_to(outside / "v3")
    traversal = _model(models, "flat", 4)  # flat@v4: weights.file leaves the folder
    manifest = json.loads((traversal / "manifest.json").read_text())
    manifest["weights"]["file"] = "../../../../etc/passwd"
    (traversal / "manifest.json").write_text(json.dumps(manifest))

    port = free_port()
    env = dict(os.environ, COMPLY_ZENOH_CONNECT=f"tcp/127.0.0.1:{port}", PYTHONUNBUFFERED="1")
    env.pop("ZENOH_CONFIG", None)
    procs: list[subprocess.Popen] = []
    session = publisher = None
    payloads: list[bytes] = []
    try:
        procs.append(start(["router", "--listen", env["COMPLY_ZENOH_CONNECT"]], env))
        time.sleep(0.3)
        predictor = start(
            [
                *("predictor", "--models", "flat@v1", "--models-dir", str(models)),
                *("--score-every-ticks", str(EVERY_TICKS)),
            ],
            env,
        )
        procs.append(predictor)
        session = open_session(embedded_config(env["COMPLY_ZENOH_CONNECT"]))
        session.declare_subscriber(KEYS.score, lambda s: payloads.append(s.payload.to_bytes()))
        _wait(
            lambda: "predictor" in alive_services(session, KEYS), 60, "alive/predictor", predictor
        )
        publisher = Publisher(session)
        publisher.thread.start()
        _wait(lambda: len(payloads) >= 5, 20, "the first scores", predictor)

        peak_kib = _vm_hwm_kib(predictor.pid)
        for version, text in (
            ("v2", f"{1 << 30} bytes, the manifest says"),
            ("v3", "v3: a symbolic link"),
            ("v4", "weights.file '../../../../etc/passwd' is not a plain file name"),
        ):
            r = query_models(session, KEYS, ModelsRequest("load", ref=f"flat@{version}"), 20)
            assert r is not None, f"no reply to load flat@{version}"
            assert not r["ok"] and text in r["error"], r["error"]
            assert [m["ref"] for m in r["models"]] == ["flat@v1"]
        grown_kib = _vm_hwm_kib(predictor.pid) - peak_kib
        assert grown_kib < 50 << 10, f"peak resident memory grew by {grown_kib} KiB"

        n = len(payloads)
        _wait(lambda: len(payloads) >= n + 5, 10, "scores after the refusals", predictor)
        assert all(Score.decode(p).models == ("flat@v1",) for p in payloads[n:])
    finally:
        if publisher is not None and publisher.thread.is_alive():
            publisher.stop()
        for p in reversed(procs):
            end(p)
        if session is not None:
            session.close()
