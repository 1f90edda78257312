"""Changing the served set while scores stream: requests of the models queryable and the watch.

Runs on the predictor's admin thread, never on the scoring path. A ``load``:

1. resolves the ref in the repository, reads its manifest and grows the tick buffer to the
   model's L·S (so its window is full by the time it is ready);
2. loads and validates it (``repository.load_model``: no link below the repository root, the
   files' sizes against the manifest before they are read, manifest, tensor shapes, finite
   weights, sha256), builds its ONNX Runtime session (from ``model.onnx``, or exported in
   memory from the weights for a version without one) and checks it against the torch
   network (``onnxnet.check_against_torch``), and checks it takes the telemetry's features
   at a whole number of ticks;
3. warms it up: a score of a zero window and one of the current real window, through the
   served graph; every output must be finite;
4. builds the new immutable set (``name@v2`` replaces a served ``name@v1``: one version per
   name) and hands it to the loop, which swaps at its next due tick;
5. replies once the swap took effect, with that tick.

Any failure leaves the served set as it was and is answered with ``ok = false`` and the
problem's text. ``unload`` and ``weights`` go through steps 4–5 only.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

from common.errors import ComplyError, MessageError, ModelError
from common.forcemodel.repository import list_models, load_model, read_manifest, resolve
from common.forcemodel.windows import sample_ticks
from services.predictor import baseline
from services.predictor.config import PredictorConfig
from services.predictor.requests import ModelsRequest, encode_reply, parse_request
from services.predictor.scorer import (
    ModelSet,
    ServedModel,
    schedule_warning,
    served_model,
    warm_up,
)
from services.predictor.stream import ScoringStream

EMPTY_WARNING = (
    "the set is empty: the predictor publishes no score until a model is loaded, and the "
    "supervisor treats missing scores as fail-safe (compliant)"
)


@dataclass
class AdminCounters:
    """Requests answered, by outcome."""

    ok: int = 0
    failed: int = 0  # valid requests that could not be done (bad model, swap time-out)
    invalid: int = 0  # malformed requests
    by_op: dict[str, int] = field(default_factory=dict)


def load_served(config: PredictorConfig, ref: str, stream: ScoringStream | None) -> ServedModel:
    """Load, validate and warm up ``ref`` from the repository; ModelError if anything is wrong.

    stream: the running loop, whose buffer grows to the model's window and whose current ticks
    are the warm-up's real window; None at start-up (zero window only).
    """
    builtin = baseline.baseline_name(ref)
    if builtin is not None:
        if builtin == baseline.MOMENTUM:
            threshold = baseline.MomentumThreshold(config.momentum_threshold_nm)
        else:
            threshold = baseline.ForceThreshold(config.force_threshold_n)
        model = ServedModel(
            name=builtin,
            version=baseline.VERSION,
            net=threshold,
            window=1,
            stride_ticks=baseline.SAMPLE_TICKS,
            sample_period_s=baseline.SAMPLE_TICKS * config.dt_s,
            score_reference=threshold.reference,
        )
        need = model.need_ticks
    else:
        path = resolve(config.models_path, ref)
        info = read_manifest(path)
        need = info.config.window * sample_ticks(info.sample_period_s, config.dt_s)
    if stream is not None:
        stream.reserve(need)  # before the (slow) load, so the window fills meanwhile
    if builtin is None:
        model = served_model(load_model(path, runtime=True), config.dt_s, config.score_samples)
    warm_up(model, stream.snapshot(need) if stream is not None else None)
    return model


def model_entry(m: ServedModel, weight: float) -> dict[str, Any]:
    """One entry of a reply's ``models`` list."""
    return {
        "ref": m.ref,
        "weight": weight,
        "window": m.window,
        "sample_period_s": m.sample_period_s,
        "loaded_tick": m.loaded_tick,
    }


class ModelAdmin:
    """Answers models requests (one at a time) and runs the watch, against one stream."""

    def __init__(
        self, config: PredictorConfig, stream: ScoringStream, log: logging.Logger | None = None
    ) -> None:
        self.config = config
        self.stream = stream
        self.log = log or logging.getLogger("predictor")
        self.counters = AdminCounters()
        self._watch_failed: set[str] = set()  # refs the watch tried and could not load
        self._next_watch = time.monotonic() + config.watch_period_s

    # -- replies ------------------------------------------------------------------------------

    def _available(self) -> dict[str, list[str]]:
        try:
            return list_models(self.config.models_path)
        except (OSError, ComplyError) as exc:
            self.log.warning("cannot list %s: %s", self.config.models_dir, exc)
            return {}

    def _reply(
        self,
        ok: bool,
        error: str = "",
        warning: str = "",
        effective_tick: int | None = None,
    ) -> bytes:
        s = self.stream.model_set
        return encode_reply(
            ok,
            [model_entry(m, w) for m, w in zip(s.models, s.weights, strict=True)],
            self._available(),
            error=error,
            warning=warning,
            effective_tick=effective_tick,
        )

    def handle(self, payload: bytes | None) -> bytes:
        """Do one request and return the reply payload (waits for the swap to take effect)."""
        try:
            request = parse_request(payload)
        except MessageError as exc:
            self.counters.invalid += 1
            self.log.warning("rejected models request: %s", exc)
            return self._reply(False, error=str(exc))
        op = request.op
        self.counters.by_op[op] = self.counters.by_op.get(op, 0) + 1
        try:
            tick, warning = self.apply(request)
        except ComplyError as exc:
            self.counters.failed += 1
            self.log.warning("%s %s failed: %s", op, request.ref or "", exc)
            return self._reply(False, error=str(exc))
        except Exception as exc:  # e.g. torch failing on a file that passed validation
            self.counters.failed += 1
            self.log.exception("%s %s failed unexpectedly", op, request.ref or "")
            return self._reply(False, error=f"{type(exc).__name__}: {exc}")
        self.counters.ok += 1
        return self._reply(True, warning=warning, effective_tick=tick)

    # -- the operations -----------------------------------------------------------------------

    def apply(self, request: ModelsRequest) -> tuple[int | None, str]:
        """Carry out a valid request; (effective tick, warning). Raises ComplyError."""
        current = self.stream.model_set
        if request.op == "list":
            return None, ""
        if request.op == "load":
            return self.load(request.ref, request.weights)
        if request.op == "unload":
            name, _, version = request.ref.partition("@")
            served = current.get(name)
            if served is None or (version and served.version != version):
                have = ", ".join(current.refs) or "none"
                raise ModelError(f"{request.ref} is not served (served: {have})")
            new = current.without(name)
            tick = self._swap(new)
            return tick, EMPTY_WARNING if not new.models else ""
        # weights
        if len(request.weights) != len(current):
            raise ModelError(
                f"{len(request.weights)} weights for {len(current)} served models "
                f"({', '.join(current.refs) or 'none'}); give one per model, in this order"
            )
        return self._swap(current.with_weights(request.weights)), ""

    def load(self, ref: str, weights: tuple[float, ...] | None = None) -> tuple[int | None, str]:
        """Load ``ref`` and serve it (replacing the served version of its name)."""
        t0 = time.perf_counter()
        if baseline.is_baseline(ref):
            name, version = baseline.baseline_name(ref), baseline.VERSION
        else:
            path = resolve(self.config.models_path, ref)  # <root>/<name>/<version>
            name, version = path.parent.name, path.name
        current = self.stream.model_set
        served = current.get(name)
        if served is not None and served.version == version and weights is None:
            return None, f"{served.ref} is already served; nothing changed"
        model = load_served(self.config, f"{name}@{version}", self.stream)
        new = current.with_model(model, weights)
        tick = self._swap(new)
        replaced = f" (replaced {served.ref})" if served is not None else ""
        self.log.info(
            "loaded %s%s in %.0f ms, serving from tick %s",
            model.ref,
            replaced,
            (time.perf_counter() - t0) * 1e3,
            tick,
        )
        warning = schedule_warning(model, self.stream.every)
        if warning:
            self.log.warning("%s", warning)
        return tick, warning

    def _swap(self, new: ModelSet) -> int | None:
        ticket = self.stream.offer(new)
        if ticket.wait(self.config.swap_timeout_s):
            return ticket.effective_tick
        if self.stream.cancel(ticket):  # it took effect just now
            return ticket.effective_tick
        raise ModelError(
            f"the new set did not take effect within {self.config.swap_timeout_s:g} s "
            "(telemetry stopped before a full window?); the old set keeps serving"
        )

    # -- the watch ----------------------------------------------------------------------------

    def watch_once(self) -> list[str]:
        """Load the newest version of every served name if it is newer; the refs loaded."""
        loaded = []
        available = self._available()
        for m in self.stream.model_set.models:
            versions = available.get(m.name, [])
            if not versions or baseline.is_baseline(m.name):
                continue
            newest = versions[-1]
            ref = f"{m.name}@{newest}"
            if int(newest[1:]) <= int(m.version[1:]) or ref in self._watch_failed:
                continue
            try:
                self.load(ref)
            except Exception as exc:  # a bad file must not end the watch
                self._watch_failed.add(ref)
                self.log.warning("watch: %s not loaded: %s", ref, exc)
                continue
            loaded.append(ref)
        return loaded

    def maybe_watch(self) -> None:
        """Run the watch if it is on and its period has passed."""
        if not self.config.watch or time.monotonic() < self._next_watch:
            return
        self._next_watch = time.monotonic() + self.config.watch_period_s
        self.watch_once()

    def summary(self) -> dict[str, Any]:
        """Request counters for the exit summary."""
        c = self.counters
        return {"ok": c.ok, "failed": c.failed, "invalid": c.invalid, "by_op": dict(c.by_op)}
