"""The served network: ForceNet as an ONNX graph run by ONNX Runtime, and its mixture's
log-likelihood in closed form in numpy.

Torch trains (``net.py``); the predictor scores with this. :func:`export_onnx` builds the graph
node by node from a ForceNet's weights (``onnx.helper``: deterministic, the same bytes for the
same weights). It computes only what a score needs (:data:`GRAPH`):

- inputs ``v`` (L, 1, input_dim) float32, the window's inputs in physical units, and
  ``judged`` (1,) int64, k: the newest k samples are judged (1 ≤ k ≤ L);
- the normalisation, every GRU layer below the top one in both directions over the whole
  window, the top layer's forward direction over the whole window, and its backward direction
  over the newest k samples only (a backward GRU starts at the newest sample: its outputs
  there depend on nothing older);
- the MDN head on the newest k samples only;
- outputs the mixture's parameters of those k steps, in normalised units as
  ``ForceNet.mixture`` defines them: ``logits`` (k, K), ``mu`` (k, K, D) and ``log_sigma``
  (k, K, D), clamped to [log 1e-3, log 1e2] and raised to the σ floor.

:class:`OnnxForceNet` runs it in ONNX Runtime (CPU provider, one intra-op and one inter-op
thread) and computes the rest in float64 numpy: the diagonal Gaussian mixture's log-density
(:func:`mixture_log_prob`, logsumexp over components, no torch.distributions), the physical
units (− Σ log σ_f) and the newest sample's mean and σ (:func:`mixture_moments`).
:func:`check_against_torch` compares it with the torch network on a few windows; the loader
refuses a model whose graph differs by more than :data:`TOLERANCE`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import ModelProto, TensorProto, helper, numpy_helper

from common.errors import ModelError
from common.forcemodel.net import _LOG_SIGMA_MAX, _LOG_SIGMA_MIN, ForceNet, NetConfig

ONNX_FILE = "model.onnx"
GRAPH = "comply.force_model.judged/1"
"""The interface of the graph (inputs ``v``, ``judged``; outputs ``logits``, ``mu``,
``log_sigma`` of the judged steps), recorded in the manifest's ``onnx.graph``."""
OPSET = 17
IR_VERSION = 8  # the IR of opset 17
TOLERANCE = 1e-5
"""Largest absolute difference from the torch network the loader accepts, on the mixture's
weights, means and log-sigmas (normalised units; :func:`check_against_torch`)."""
CHECK_WINDOWS = 4
"""Windows the loader checks a graph on: the manifest's ``onnx.check_windows`` (validation
windows recorded at training) or, without them, this many synthetic ones."""
MAX_CHECK_WINDOWS = 64
_LOG_2PI = math.log(2.0 * math.pi)
_INT64_MAX = np.iinfo(np.int64).max


# --------------------------------------------------------------------------- closed form


def _logsumexp(a: np.ndarray) -> np.ndarray:
    """log Σ exp(a) over the last axis; −inf where every term is −inf, NaN where one is NaN
    (callers hold ``np.errstate(all="ignore")``)."""
    top = a.max(-1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    return np.log(np.exp(a - top).sum(-1)) + top[..., 0]


def _log_softmax(logits: np.ndarray) -> np.ndarray:
    """log π (..., K) of float64 logits (..., K); NaN if a logit is not finite."""
    top = logits.max(-1, keepdims=True)
    return logits - (np.log(np.exp(logits - top).sum(-1, keepdims=True)) + top)


def _log_prob(log_w: np.ndarray, mu: np.ndarray, log_sigma: np.ndarray, x: np.ndarray):
    z = (x[..., None, :] - mu) * np.exp(-log_sigma)  # (..., K, D)
    comp = log_w - 0.5 * (z * z).sum(-1) - log_sigma.sum(-1)  # (..., K)
    return _logsumexp(comp) - 0.5 * mu.shape[-1] * _LOG_2PI


def _moments(log_w: np.ndarray, mu: np.ndarray, log_sigma: np.ndarray):
    w = np.exp(log_w)[..., None]  # (..., K, 1)
    mean = (w * mu).sum(-2)
    var = (w * np.exp(2.0 * log_sigma)).sum(-2) + (w * (mu - mean[..., None, :]) ** 2).sum(-2)
    return mean, var


def _f64(*arrays) -> list[np.ndarray]:
    return [np.asarray(a, dtype=np.float64) for a in arrays]


def mixture_log_prob(
    logits: np.ndarray, mu: np.ndarray, log_sigma: np.ndarray, x: np.ndarray
) -> np.ndarray:
    """log p(x) of the Gaussian mixture with diagonal covariance that ``ForceNet.mixture``
    defines, in float64 and closed form:

    log p(x) = logsumexp_k [ log π_k − Σ_d ( ½ z_kd² + log σ_kd + ½ log 2π ) ],
    π = softmax(logits), z_kd = (x_d − μ_kd) / σ_kd, σ = exp(log_sigma).

    logits (..., K); mu, log_sigma (..., K, D); x (..., D). Returns (...,). Units are those of
    x (normalised for the network's outputs). Non-finite parameters give NaN, no warning.
    """
    logits, mu, log_sigma, x = _f64(logits, mu, log_sigma, x)
    with np.errstate(all="ignore"):
        return _log_prob(_log_softmax(logits), mu, log_sigma, x)


def mixture_moments(
    logits: np.ndarray, mu: np.ndarray, log_sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance (..., D) of the mixture, float64: mean Σ π_k μ_k and variance
    Σ π_k σ_k² + Σ π_k (μ_k − mean)² (``MixtureSameFamily.mean`` / ``.variance``)."""
    logits, mu, log_sigma = _f64(logits, mu, log_sigma)
    with np.errstate(all="ignore"):
        return _moments(_log_softmax(logits), mu, log_sigma)


# --------------------------------------------------------------------------- export


def _gru_weights(net: ForceNet, layer: int, reverse: bool) -> tuple[np.ndarray, ...]:
    """W (3H, in), R (3H, H), B (6H,) of one direction of one layer in ONNX's gate order
    (z, r, h; torch's is r, z, n) and bias layout (Wb then Rb)."""
    sfx = f"_l{layer}" + ("_reverse" if reverse else "")
    g = net.gru
    h = net.config.hidden
    order = np.r_[h : 2 * h, 0:h, 2 * h : 3 * h]

    def t(name: str) -> np.ndarray:
        return getattr(g, name + sfx).detach().cpu().numpy().astype(np.float32)[order]

    w, r = t("weight_ih"), t("weight_hh")
    b = np.concatenate([t("bias_ih"), t("bias_hh")])
    return w, r, b


def export_onnx(net: ForceNet) -> bytes:
    """The ONNX graph (:data:`GRAPH`) of ``net``, serialised; the same bytes for the same
    weights."""
    c = net.config
    k_, d_, h_ = c.components, c.output_dim, c.hidden
    inits: list = []

    def const(name: str, value) -> str:
        inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def buf(name: str) -> np.ndarray:
        return getattr(net, name).detach().cpu().numpy().astype(np.float32)

    nodes = [
        helper.make_node("Sub", ["v", const("in_mean", buf("in_mean"))], ["v_c"]),
        helper.make_node("Div", ["v_c", const("in_std", buf("in_std"))], ["x0"]),
        helper.make_node("Neg", ["judged"], ["tail_start"]),
    ]
    const("tail_end", np.array([_INT64_MAX], np.int64))
    const("axis0", np.array([0], np.int64))
    x = "x0"

    def gru(name: str, inp: str, layer: int, directions: Sequence[bool], out: str) -> None:
        ws = [_gru_weights(net, layer, rev) for rev in directions]
        w, r, b = (np.stack([p[i] for p in ws]) for i in range(3))
        direction = (
            "bidirectional" if len(directions) == 2 else "reverse" if directions[0] else "forward"
        )
        nodes.append(
            helper.make_node(
                "GRU",
                [inp, const(f"{name}_W", w), const(f"{name}_R", r), const(f"{name}_B", b)],
                [out],
                hidden_size=h_,
                direction=direction,
                linear_before_reset=1,
            )
        )

    for layer in range(c.layers - 1):
        gru(f"gru{layer}", x, layer, (False, True), f"y{layer}")  # (L, 2, 1, H)
        nodes += [
            helper.make_node("Transpose", [f"y{layer}"], [f"y{layer}_t"], perm=[0, 2, 1, 3]),
            helper.make_node(
                "Reshape",
                [f"y{layer}_t", const(f"shape{layer}", np.array([-1, 1, 2 * h_], np.int64))],
                [f"x{layer + 1}"],
            ),
        ]
        x = f"x{layer + 1}"
    top = c.layers - 1
    gru("top_fwd", x, top, (False,), "yf")  # (L, 1, 1, H)
    nodes += [
        helper.make_node("Slice", [x, "tail_start", "tail_end", "axis0"], ["x_tail"]),
        helper.make_node("Slice", ["yf", "tail_start", "tail_end", "axis0"], ["yf_tail"]),
    ]
    gru("top_bwd", "x_tail", top, (True,), "yb")  # (k, 1, 1, H)
    head_w = net.head.weight.detach().cpu().numpy().astype(np.float32)
    head_b = net.head.bias.detach().cpu().numpy().astype(np.float32)
    nodes += [
        helper.make_node("Concat", ["yf_tail", "yb"], ["h_cat"], axis=3),
        helper.make_node(
            "Reshape", ["h_cat", const("shape_h", np.array([-1, 2 * h_], np.int64))], ["h"]
        ),
        helper.make_node(
            "Gemm", ["h", const("head_W", head_w), const("head_B", head_b)], ["out"], transB=1
        ),
        helper.make_node(
            "Slice",
            [
                "out",
                const("s0", np.array([0], np.int64)),
                const("s1", np.array([k_], np.int64)),
                const("axis1", np.array([1], np.int64)),
            ],
            ["logits"],
        ),
        helper.make_node(
            "Slice",
            ["out", "s1", const("s2", np.array([k_ + k_ * d_], np.int64)), "axis1"],
            ["mu_flat"],
        ),
        helper.make_node(
            "Slice",
            ["out", "s2", const("s3", np.array([k_ + 2 * k_ * d_], np.int64)), "axis1"],
            ["ls_flat"],
        ),
        helper.make_node(
            "Reshape", ["mu_flat", const("shape_kd", np.array([-1, k_, d_], np.int64))], ["mu"]
        ),
        helper.make_node("Reshape", ["ls_flat", "shape_kd"], ["ls_raw"]),
        helper.make_node(
            "Clip",
            [
                "ls_raw",
                const("ls_min", np.float32(_LOG_SIGMA_MIN)),
                const("ls_max", np.float32(_LOG_SIGMA_MAX)),
            ],
            ["ls_clip" if c.sigma_floor_n > 0 or c.sigma_floor_share > 0 else "log_sigma"],
        ),
    ]
    if c.sigma_floor_share > 0:  # ForceNet.mixture's per-sample floor, on the judged samples
        t = c.target_input
        nodes += [
            helper.make_node("Slice", ["v", "tail_start", "tail_end", "axis0"], ["v_tail"]),
            helper.make_node(
                "Slice",
                [
                    "v_tail",
                    const("t0", np.array([t], np.int64)),
                    const("t1", np.array([t + 1], np.int64)),
                    const("axis2", np.array([2], np.int64)),
                ],
                ["f_target"],
            ),  # (k, 1, 1)
            helper.make_node("Abs", ["f_target"], ["f_abs"]),
            helper.make_node(
                "Mul", ["f_abs", const("floor_share", np.float32(c.sigma_floor_share))], ["f_share"]
            ),
            helper.make_node(
                "Max", ["f_share", const("floor_n", np.float32(c.sigma_floor_n))], ["floor_phys"]
            ),
            helper.make_node("Div", ["floor_phys", const("out_std", buf("out_std"))], ["floor_r"]),
            helper.make_node("Log", ["floor_r"], ["ls_floor"]),  # (k, 1, D)
            helper.make_node("Max", ["ls_clip", "ls_floor"], ["log_sigma"]),
        ]
    elif c.sigma_floor_n > 0:
        with torch.no_grad():  # exactly ForceNet.mixture's float32 floor
            floor = torch.log(c.sigma_floor_n / net.out_std).cpu().numpy().astype(np.float32)
        nodes.append(helper.make_node("Max", ["ls_clip", const("ls_floor", floor)], ["log_sigma"]))
    graph = helper.make_graph(
        nodes,
        "comply_force_model",
        [
            helper.make_tensor_value_info("v", TensorProto.FLOAT, [c.window, 1, c.input_dim]),
            helper.make_tensor_value_info("judged", TensorProto.INT64, [1]),
        ],
        [
            helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["k", k_]),
            helper.make_tensor_value_info("mu", TensorProto.FLOAT, ["k", k_, d_]),
            helper.make_tensor_value_info("log_sigma", TensorProto.FLOAT, ["k", k_, d_]),
        ],
        initializer=inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="comply",
        doc_string=GRAPH,
    )
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString(deterministic=True)


# --------------------------------------------------------------------------- serving


def _tensors(graph):
    """Every tensor of an ONNX graph: initializers, sparse ones and node attributes, with
    subgraphs'."""
    yield from graph.initializer
    for sparse in graph.sparse_initializer:
        yield from (sparse.values, sparse.indices)
    for node in graph.node:
        for a in node.attribute:
            if a.HasField("t"):
                yield a.t
            yield from a.tensors
            if a.HasField("sparse_tensor"):
                yield from (a.sparse_tensor.values, a.sparse_tensor.indices)
            for g in (*([a.g] if a.HasField("g") else []), *a.graphs):
                yield from _tensors(g)


def _check_file(blob: bytes, where: str) -> None:
    """Refuse what ONNX Runtime should never be handed: not an ONNX model, tensors stored
    outside the file (``external_data``: a path ORT would open, past the repository's checks),
    operators of a domain other than the standard one."""
    model = ModelProto()
    try:
        model.ParseFromString(blob)
    except Exception as e:  # protobuf's DecodeError and friends
        raise ModelError(f"{where}: not an ONNX model ({type(e).__name__}: {e})") from None
    if not model.HasField("graph"):
        raise ModelError(f"{where}: not an ONNX model (no graph)")
    if any(t.data_location == TensorProto.EXTERNAL for t in _tensors(model.graph)):
        raise ModelError(f"{where}: a tensor is stored outside the file (external data)")
    domains = sorted({o.domain for o in model.opset_import} - {"", "ai.onnx"})
    if domains:
        raise ModelError(f"{where}: operators of domains {domains}; only the standard one")


class OnnxForceNet:
    """One model's graph in an ONNX Runtime session, and the numpy rest of a score.

    config: the architecture. out_mean, out_std: the output normalisation (float64).
    where: how errors name the model (its file or ``name@version``).
    """

    def __init__(self, blob: bytes, net: ForceNet, where: str) -> None:
        _check_file(blob, where)
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1  # the other core is the 1 kHz controller's and sim's
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3  # errors only
        try:
            self.session = ort.InferenceSession(blob, options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime's own exception types
            raise ModelError(f"{where}: ONNX Runtime refuses it ({e})") from None
        c = self.config = net.config
        want_in = {
            "v": ("tensor(float)", [c.window, 1, c.input_dim]),
            "judged": ("tensor(int64)", [1]),
        }
        have_in = {i.name: (i.type, i.shape) for i in self.session.get_inputs()}
        have_out = [o.name for o in self.session.get_outputs()]
        if have_in != want_in or have_out != ["logits", "mu", "log_sigma"]:
            raise ModelError(
                f"{where}: the graph takes {have_in} and gives {have_out}; {GRAPH} takes "
                f"{want_in} and gives logits, mu, log_sigma"
            )
        self.where = where
        self.out_mean = net.out_mean.detach().cpu().numpy().astype(np.float64)
        self.out_std = net.out_std.detach().cpu().numpy().astype(np.float64)
        self._log_std_sum = float(np.sum(np.log(self.out_std)))
        self._judged = {}

    def params(self, v: np.ndarray, judged: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The mixture's parameters of the newest ``judged`` steps of window ``v`` (L, input_dim)
        [physical units]: logits (k, K), mu (k, K, D), log_sigma (k, K, D), normalised units,
        float32."""
        k = self._judged.get(judged)
        if k is None:
            if not 1 <= judged <= self.config.window:
                raise ModelError(f"judged = {judged}: expected 1 to {self.config.window}")
            k = self._judged[judged] = np.array([judged], dtype=np.int64)
        x = np.ascontiguousarray(v, dtype=np.float32).reshape(self.config.window, 1, -1)
        logits, mu, log_sigma = self.session.run(None, {"v": x, "judged": k})
        return logits, mu, log_sigma

    def scale_correction(self, v_judged: np.ndarray) -> float:
        """``ForceNet.scale_correction`` summed over the judged samples (k, input_dim)."""
        c = self.config
        if c.sigma_floor_share <= 0:
            return 0.0
        target = np.abs(np.asarray(v_judged, dtype=np.float32)[:, c.target_input].astype(float))
        ratio = target * c.sigma_floor_share / max(c.sigma_floor_n, 1e-6)
        return float(c.output_dim * np.log(np.maximum(ratio, 1.0)).sum())

    def window(
        self, v: np.ndarray, f: np.ndarray, samples: int = 0
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """(ℓ, μ, σ) of one window, as the torch path's ``scorer.model_window``: ℓ the sum of
        log p(f_t | V) over the newest ``samples`` steps (0: all L) [log N⁻³], μ and σ the
        predicted mean and standard deviation of the newest sample (3,) [N], float64.

        v: (L, input_dim) [m/s, rad/s, N]; f: (L, output_dim) [N] (only its newest rows are
        read). Non-finite network outputs give NaN or ±inf, never an exception.
        """
        k = samples or self.config.window
        if not 0 <= samples <= self.config.window:
            raise ModelError(f"samples = {samples}: expected 0 (whole window) to {len(v)}")
        logits, mu, log_sigma = _f64(*self.params(v, k))
        f_n = (np.asarray(f[-k:], dtype=np.float64) - self.out_mean) / self.out_std
        with np.errstate(all="ignore"):  # :func:`mixture_log_prob`, :func:`mixture_moments`
            log_w = _log_softmax(logits)
            score = float(_log_prob(log_w, mu, log_sigma, f_n).sum()) - k * self._log_std_sum
            score += self.scale_correction(v[-k:])
            mean, var = _moments(log_w[-1], mu[-1], log_sigma[-1])
            return score, mean * self.out_std + self.out_mean, np.sqrt(var) * self.out_std


# --------------------------------------------------------------------------- validation


def synthetic_windows(net: ForceNet, n: int = CHECK_WINDOWS) -> np.ndarray:
    """Deterministic check windows (n, L, input_dim) float32: the input mean, then samples of
    N(in_mean, in_std²), as the training data spread."""
    c = net.config
    mean = net.in_mean.detach().cpu().numpy().astype(np.float64)
    std = net.in_std.detach().cpu().numpy().astype(np.float64)
    rng = np.random.default_rng(20261224)
    z = rng.standard_normal((n, c.window, c.input_dim))
    z[0] = 0.0
    return (mean + std * z).astype(np.float32)


def check_windows_of(manifest_onnx: dict | None, config: NetConfig, where: str):
    """The manifest's ``onnx.check_windows`` as (n, L, input_dim) float32, or None if it has
    none; ModelError if they are not n ≤ :data:`MAX_CHECK_WINDOWS` finite windows of the
    architecture's shape."""
    if not isinstance(manifest_onnx, dict) or manifest_onnx.get("check_windows") is None:
        return None
    raw = manifest_onnx["check_windows"]
    shape = f"a list of 1–{MAX_CHECK_WINDOWS} windows of {config.window} × {config.input_dim}"
    try:
        w = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise ModelError(f"{where}: onnx.check_windows is not {shape} numbers") from None
    ok = w.ndim == 3 and 1 <= w.shape[0] <= MAX_CHECK_WINDOWS
    if not ok or w.shape[1:] != (config.window, config.input_dim) or not np.isfinite(w).all():
        raise ModelError(f"{where}: onnx.check_windows is not {shape} finite numbers")
    return w.astype(np.float32)


def check_against_torch(
    runtime: OnnxForceNet, net: ForceNet, windows: np.ndarray, where: str
) -> float:
    """Largest absolute difference between ``runtime`` and the torch ``net`` on ``windows``
    (n, L, input_dim): the mixture's weights π, means μ and log-sigmas (normalised units) of
    every step with all L steps judged, and of the newest step with one judged. Raises
    ModelError naming ``where``, what differs and by how much if it exceeds
    :data:`TOLERANCE`.

    The parameters, not the log-likelihood: the numpy closed form is the same code for every
    model, and the log-likelihood of a sharp model is ill-conditioned in float32 (``flat/v1``
    predicts σ of 1e-3 of its spread: float32's 1e-7 in μ becomes 1e-4 in log p, and torch in
    float32 differs from torch in float64 by 3e-4 there)."""
    L = net.config.window
    worst, what = 0.0, ""
    with torch.inference_mode():
        mix = net.mixture(torch.from_numpy(np.ascontiguousarray(windows, dtype=np.float32)))
        comp = mix.component_distribution.base_dist
        want_all = (
            mix.mixture_distribution.probs.double().numpy(),
            comp.loc.double().numpy(),
            comp.scale.log().double().numpy(),
        )
    for i, v in enumerate(windows):
        for k in (L, 1):
            logits, mu, log_sigma = _f64(*runtime.params(v, k))
            with np.errstate(all="ignore"):
                pi = np.exp(_log_softmax(logits))
            for name, got, want in zip(
                ("mixture weights", "means", "log-sigmas"),
                (pi, mu, log_sigma),
                want_all,
                strict=True,
            ):
                want = want[i, L - k :]
                err = float(np.max(np.abs(got - want))) if got.shape == want.shape else math.inf
                err = err if math.isfinite(err) else math.inf  # NaN: as far off as can be
                if err > worst or not what:
                    worst, what = err, f"{name} (check window {i}, {k} judged)"
    if not worst <= TOLERANCE:
        raise ModelError(
            f"{where}: the ONNX graph differs from the torch network by {worst:.3g} in the "
            f"{what}, more than the {TOLERANCE:g} allowed: it is not this model's graph"
        )
    return worst
