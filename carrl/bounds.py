"""Certified bounds on Q-values over an L_p ball around an observation.

``q_bounds`` bounds every Q-value of a ReLU network over the ball
``{s : ||(s - obs) / eps||_p <= 1}`` (only the dimensions with ``eps > 0`` move) with interval
bound propagation ("ibp"), Fast-Lin ("fast-lin": one slope ``u / (u - l)`` for both ReLU lines, as
in the paper) or CROWN ("crown": same upper line, adaptive lower slope). Fast-Lin and CROWN get
their intermediate bounds from the same linear back-substitution and finish with the closed form of
paper eq. 9, ``-||eps o A||_q + A obs + ...`` with ``1/p + 1/q = 1``. All actions and all batch
entries are bounded together: the only Python loops run over layers.

The arithmetic is written once over arrays that support the operators both numpy and torch share
(``@``, ``*``, ``abs``, in-place ``+=``...), plus four spelled-out operations (``_Ops``). Small
batches run it on numpy views of the weights, where an operation costs about a microsecond instead
of torch's several (the CARRL policy bounds one observation per step); large batches run it in
torch, whose matrix products fold the batch into one GEMM.

``exact_q_lower`` computes the true minimum of each Q-value over the ball (p in {1, inf}) by a big-M
mixed-integer program (scipy's HiGHS ``milp``): the ground truth the relaxations are measured
against, for small networks only.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from carrl.networks import linear_relu_layers

__all__ = ["QBounds", "PreparedNet", "prepare", "q_bounds", "exact_q_lower", "METHODS"]

METHODS = ("ibp", "fast-lin", "crown")
_DUAL = {1.0: math.inf, 2.0: 2.0, math.inf: 1.0}  # p -> q with 1/p + 1/q = 1
_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}
# Batches up to this size run on numpy (per-operation overhead dominates), larger ones on torch.
_NUMPY_MAX_BATCH = 32
# Batches at least this large drop the input columns with eps = 0 before back-substitution (they
# add nothing to the dual norm); for small batches the indexing costs more than it saves.
_DROP_EXACT_INPUTS_MIN_BATCH = 16

Array = Any  # torch.Tensor or np.ndarray, one kind per call


@dataclass(frozen=True)
class QBounds:
    """Certified bounds: ``lower <= Q(s, a) <= upper`` for every ``s`` in the ball.

    Both are ``(B, n_actions)`` tensors (``B = 1`` for a 1-D observation).
    """

    lower: torch.Tensor
    upper: torch.Tensor


@dataclass(frozen=True, eq=False)
class _Ops:
    """The operations whose spelling differs between numpy and torch."""

    clamp_min: Callable[[Array, float], Array]
    clamp_max: Callable[[Array, float], Array]
    amax: Callable[[Array], Array]  # over the last dimension
    cast: Callable[[Array, Array], Array]  # bool array -> dtype of the second argument
    cat: Callable[[list[Array]], Array]  # along the last dimension
    addcmul: Callable[[Array, Array, Array], Array]  # acc += a * b in place, returns acc
    # a * b, a @ b and min(x, v) for the large (B, rows, width) arrays; torch writes them into
    # per-thread scratch buffers reused across calls (key: the step), numpy allocates
    mul_into: Callable[[Array, Array, tuple], Array]
    matmul_into: Callable[[Array, Array, tuple], Array]
    clamp_max_into: Callable[[Array, float, tuple], Array]


_SCRATCH = threading.local()


def _scratch(key: tuple, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """A buffer reused by the same step of later calls in this thread.

    Fresh multi-megabyte tensors cost page faults on every call (the allocator returns them to
    the OS); reusing them made CROWN at batch 1024 about 1.4x faster here. One buffer per step,
    replaced when the shape changes, so memory stays bounded. Results never alias a buffer.
    """
    buffers = getattr(_SCRATCH, "buffers", None)
    if buffers is None:
        buffers = _SCRATCH.buffers = {}
    buf = buffers.get(key)
    if buf is None or buf.shape != shape or buf.dtype != dtype:
        buf = buffers[key] = torch.empty(shape, dtype=dtype)
    return buf


def _torch_mul_into(a: torch.Tensor, b: torch.Tensor, key: tuple) -> torch.Tensor:
    shape = tuple(torch.broadcast_shapes(a.shape, b.shape))
    return torch.mul(a, b, out=_scratch(key, shape, a.dtype))


def _torch_matmul_into(a: torch.Tensor, b: torch.Tensor, key: tuple) -> torch.Tensor:
    shape = (*torch.broadcast_shapes(a.shape[:-2], b.shape[:-2]), a.shape[-2], b.shape[-1])
    return torch.matmul(a, b, out=_scratch(key, shape, a.dtype))


def _torch_clamp_max_into(x: torch.Tensor, value: float, key: tuple) -> torch.Tensor:
    return torch.clamp(x, max=value, out=_scratch(key, tuple(x.shape), x.dtype))


_TORCH_OPS = _Ops(
    clamp_min=lambda x, v: x.clamp(min=v),
    clamp_max=lambda x, v: x.clamp(max=v),
    amax=lambda x: x.amax(-1),
    cast=lambda x, like: x.to(like.dtype),
    cat=lambda xs: torch.cat(xs, -1),
    addcmul=lambda acc, a, b: acc.addcmul_(a, b),
    mul_into=_torch_mul_into,
    matmul_into=_torch_matmul_into,
    clamp_max_into=_torch_clamp_max_into,
)
_NUMPY_OPS = _Ops(
    clamp_min=np.maximum,
    clamp_max=np.minimum,
    amax=lambda x: x.max(-1),
    cast=lambda x, like: x.astype(like.dtype),
    cat=lambda xs: np.concatenate(xs, -1),
    addcmul=lambda acc, a, b: np.add(acc, a * b, out=acc),
    mul_into=lambda a, b, key: a * b,
    matmul_into=lambda a, b, key: a @ b,
    clamp_max_into=lambda x, value, key: np.minimum(x, value),
)


@dataclass(frozen=True, eq=False)
class _Spec:
    """Rows ``[W; -W]`` of one layer: their lower bounds are the layer's lower and -upper bounds."""

    rows: Array  # (2 n_out, n_in)
    bias: Array  # (2 n_out,)
    pos: Array  # rows clamped at >= 0
    neg: Array  # rows clamped at <= 0
    pos_t: Array  # pos.T, contiguous
    neg_t: Array  # neg.T, contiguous


@dataclass(frozen=True, eq=False)
class _Params:
    """All weight-derived arrays of one backend (numpy ones are views of the torch ones)."""

    ops: _Ops
    weights: tuple[Array, ...]  # W_i, (n_{i+1}, n_i)
    biases: tuple[Array, ...]  # b_i, (n_{i+1},)
    weights_t: tuple[Array, ...]  # W_i.T, contiguous
    abs_weights_t: tuple[Array, ...]  # |W_i|.T, contiguous (IBP radii, L_inf first layer)
    specs: tuple[_Spec | None, ...]  # per layer; None for the first layer
    tiny: float  # smallest positive normal number of the dtype


@dataclass(frozen=True, eq=False)
class PreparedNet:
    """A snapshot of a Linear/ReLU network's weights in the shapes bound propagation needs.

    Build it once with ``prepare(net)`` and hand it to ``q_bounds`` in hot loops (the CARRL policy
    decides every step). It copies the weights: re-prepare after the network is trained further.
    """

    torch_params: _Params
    numpy_params: _Params

    @property
    def weights(self) -> tuple[torch.Tensor, ...]:
        return self.torch_params.weights

    @property
    def biases(self) -> tuple[torch.Tensor, ...]:
        return self.torch_params.biases

    @property
    def n_inputs(self) -> int:
        return self.weights[0].shape[1]

    @property
    def n_outputs(self) -> int:
        return self.weights[-1].shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.weights[0].dtype


def prepare(net: Any, dtype: torch.dtype | None = None) -> PreparedNet:
    """Extract and precompute the network's ``(W, b)`` list once (``q_bounds`` accepts the result).

    ``net`` is anything ``carrl.networks.q_network`` accepts, or a ``PreparedNet`` (returned as is
    when the dtype matches). ``dtype`` (``torch.float32`` or ``torch.float64``) defaults to the
    network's parameter dtype; the bounds are computed in it.
    """
    if isinstance(net, PreparedNet):
        if dtype is None or dtype == net.dtype:
            return net
        layers = list(zip(net.weights, net.biases, strict=True))
    else:
        layers = linear_relu_layers(net)
    if dtype is None:
        dtype = layers[0][0].dtype
    if dtype not in _NUMPY_DTYPES:
        raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    weights = [w.detach().to(device="cpu", dtype=dtype).clone().contiguous() for w, _ in layers]
    biases = [b.detach().to(device="cpu", dtype=dtype).clone().contiguous() for _, b in layers]
    specs: list[_Spec | None] = [None]
    for w, b in zip(weights[1:], biases[1:], strict=True):
        rows = torch.cat([w, -w])
        pos, neg = rows.clamp(min=0), rows.clamp(max=0)
        bias = torch.cat([b, -b])
        specs.append(_Spec(rows, bias, pos, neg, pos.T.contiguous(), neg.T.contiguous()))
    torch_params = _Params(
        ops=_TORCH_OPS,
        weights=tuple(weights),
        biases=tuple(biases),
        weights_t=tuple(w.T.contiguous() for w in weights),
        abs_weights_t=tuple(w.abs().T.contiguous() for w in weights),
        specs=tuple(specs),
        tiny=torch.finfo(dtype).tiny,
    )

    def views(ts: tuple[torch.Tensor, ...]) -> tuple[np.ndarray, ...]:
        return tuple(t.numpy() for t in ts)

    numpy_params = _Params(
        ops=_NUMPY_OPS,
        weights=views(torch_params.weights),
        biases=views(torch_params.biases),
        weights_t=views(torch_params.weights_t),
        abs_weights_t=views(torch_params.abs_weights_t),
        specs=tuple(
            None if s is None else _Spec(*views((s.rows, s.bias, s.pos, s.neg, s.pos_t, s.neg_t)))
            for s in torch_params.specs
        ),
        tiny=torch_params.tiny,
    )
    return PreparedNet(torch_params, numpy_params)


def q_bounds(
    net: Any, obs: Any, eps: Any, p: float = math.inf, method: str = "crown"
) -> QBounds:
    """Certified lower and upper bounds of every Q-value over the ``eps``-ball around ``obs``.

    ``obs``: ``(n,)`` or ``(B, n)``; ``eps``: scalar, ``(n,)`` or ``(B, n)``, every entry >= 0 (zero
    entries are exact inputs); ``p`` in {1, 2, inf}; ``method`` in {"ibp", "fast-lin", "crown"}.
    Returns ``QBounds`` with ``(B, n_actions)`` tensors in the prepared network's dtype.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    q = _dual(p)
    prepared = prepare(net)
    use_numpy = _batch_size(obs) <= _NUMPY_MAX_BATCH
    params = prepared.numpy_params if use_numpy else prepared.torch_params
    x0, eps_a = _check_inputs(prepared, obs, eps, use_numpy)
    with torch.no_grad():
        if method == "ibp":
            lower, upper = _ibp(params, x0, eps_a, q)
        else:
            lower, upper = _linear_bounds(params, x0, eps_a, q, adaptive=method == "crown")[-1]
    if use_numpy:
        return QBounds(torch.from_numpy(lower), torch.from_numpy(upper))
    return QBounds(lower, upper)


# --------------------------------------------------------------------------------- validation
def _dual(p: Any) -> float:
    if isinstance(p, bool) or not isinstance(p, int | float | np.integer | np.floating):
        raise ValueError(f"p must be 1, 2 or inf, got {p!r}")
    q = _DUAL.get(float(p))
    if q is None:
        raise ValueError(f"p must be 1, 2 or inf, got {p!r}")
    return q


def _batch_size(obs: Any) -> int:
    shape = getattr(obs, "shape", None)
    if shape is None:
        shape = np.shape(obs)
    return 1 if len(shape) < 2 else int(shape[0])


def _check_inputs(
    net: PreparedNet, obs: Any, eps: Any, use_numpy: bool
) -> tuple[Array, Array]:
    """Return ``obs`` as ``(B, n)``, ``eps`` as ``(1 or B, n)`` arrays; ValueError if bad."""
    n = net.n_inputs
    if use_numpy:
        dtype = _NUMPY_DTYPES[net.dtype]
        x0 = _to_numpy(obs, dtype)
    else:
        x0 = torch.as_tensor(obs, dtype=net.dtype).detach().cpu()
    if x0.ndim == 1:
        x0 = x0[None, :]
    if x0.ndim != 2 or x0.shape[1] != n:
        raise ValueError(f"obs must have shape (n,) or (B, n) with n = {n}, got {tuple(x0.shape)}")
    if not bool((abs(x0) < math.inf).all()):
        raise ValueError("obs contains NaN or inf")
    if isinstance(eps, int | float) and not isinstance(eps, bool):
        if not math.isfinite(eps):
            raise ValueError(f"eps must be finite, got {eps}")
        if eps < 0:
            raise ValueError(f"eps must be >= 0, got {eps}")
        if use_numpy:
            return x0, np.full((1, n), eps, dtype=dtype)
        return x0, torch.full((1, n), float(eps), dtype=net.dtype)
    if use_numpy:
        eps_a = _to_numpy(eps, dtype)
    else:
        eps_a = torch.as_tensor(eps, dtype=net.dtype).detach().cpu()
    batch = x0.shape[0]
    if eps_a.ndim == 0:
        eps_a = np.broadcast_to(eps_a, (1, n)) if use_numpy else eps_a.expand(1, n)
    elif eps_a.ndim == 1 and eps_a.shape[0] == n:
        eps_a = eps_a[None, :]
    elif not (eps_a.ndim == 2 and eps_a.shape[1] == n and eps_a.shape[0] == batch):
        raise ValueError(
            f"eps must be a scalar or have shape (n,) = ({n},) or (B, n) = ({batch}, {n}) "
            f"matching obs, got {tuple(eps_a.shape)}"
        )
    if not bool((abs(eps_a) < math.inf).all()):
        raise ValueError("eps contains NaN or inf")
    if not bool((eps_a >= 0).all()):
        raise ValueError("eps must be >= 0 everywhere, got a negative entry")
    return x0, eps_a


def _to_numpy(value: Any, dtype: type) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=dtype)


# --------------------------------------------------------------------------------- the math
def _norm(scaled: Array, q: float, ops: _Ops) -> Array:
    """Row norms ``||.||_q`` of coefficients already scaled by ``eps`` (last dimension)."""
    if q == 1.0:
        return abs(scaled).sum(-1)
    if q == 2.0:
        return (scaled * scaled).sum(-1) ** 0.5
    return ops.amax(abs(scaled))


def _first_layer(p: _Params, x0: Array, eps: Array, q: float) -> tuple[Array, Array, Array]:
    """Centre and radius of the first pre-activation (exact: paper eq. 9 for one linear layer).

    Also returns ``W_0 o eps`` (``(n_1, n_0)``, or ``(B, n_1, n_0)`` for a per-entry ``eps``): the
    last back-substitution step multiplies by it, so the final coefficients come out scaled by
    ``eps`` and the dual norm is a plain row norm.
    """
    center = x0 @ p.weights_t[0] + p.biases[0]
    scaled_w0 = p.weights[0] * (eps if eps.shape[0] == 1 else eps[:, None, :])
    return center, _norm(scaled_w0, q, p.ops), scaled_w0


def _ibp(p: _Params, x0: Array, eps: Array, q: float) -> tuple[Array, Array]:
    """Interval bound propagation (first layer exact over the L_p ball, boxes afterwards)."""
    if q == 1.0:
        center = x0 @ p.weights_t[0] + p.biases[0]
        radius = eps @ p.abs_weights_t[0]
    else:
        center, radius, _ = _first_layer(p, x0, eps, q)
    for w_t, abs_w_t, b in zip(p.weights_t[1:], p.abs_weights_t[1:], p.biases[1:], strict=True):
        lo = p.ops.clamp_min(center - radius, 0.0)
        hi = p.ops.clamp_min(center + radius, 0.0)
        center = ((lo + hi) * 0.5) @ w_t + b
        radius = ((hi - lo) * 0.5) @ abs_w_t
    return center - radius, center + radius


@dataclass(frozen=True, eq=False)
class _Relaxation:
    """ReLU lines on [l, u]: ``lower_slope * z <= relu(z) <= upper_slope * z + intercept``."""

    lower_slope: Array  # CROWN: 0 or 1 on unstable neurons; Fast-Lin: = upper_slope
    upper_slope: Array  # u / (u - l) on unstable neurons, 1 active, 0 inactive
    intercept: Array  # -upper_slope * l on unstable neurons, else 0
    slope_gap: Array | None  # upper_slope - lower_slope (CROWN only)


def _relax(p: _Params, lower: Array, upper: Array, adaptive: bool) -> _Relaxation:
    up = p.ops.clamp_min(upper, 0.0)
    neg_lo = p.ops.clamp_min(-lower, 0.0)
    # 0/0 only where l = u = 0: relu is exactly 0 there, slope 0 is right.
    slope = up / p.ops.clamp_min(up + neg_lo, p.tiny)
    neg_lo *= slope
    if not adaptive:
        return _Relaxation(slope, slope, neg_lo, None)
    lower_slope = p.ops.cast(upper + lower > 0, slope)  # 1 if u > -l (active: 1, inactive: 0)
    return _Relaxation(lower_slope, slope, neg_lo, slope - lower_slope)


def _rowdot(coeff: Array, vec: Array) -> Array:
    """``coeff[b] @ vec[b]`` for ``(B, S, n)`` and ``(B, n)``, as one batched row-times-matrix."""
    return (vec[:, None, :] @ coeff.mT)[:, 0]


def _crown_back_substitute(
    p: _Params, k: int, relax: list[_Relaxation], center0: Array, scaled_w0: Array, q: float
) -> Array:
    """CROWN lower bounds of the rows ``[W_k; -W_k]`` acting on ``relu(z_{k-1})``.

    Each ReLU is replaced by its lower line where the row's coefficient is >= 0 and by its upper
    line where it is < 0; each Linear is folded in. Returns ``(B, 2 n_k)``: the first half are
    lower bounds of ``z_k``, the second half negated upper bounds. The first layer is folded in
    through its centre ``W_0 obs + b_0`` (the constant, including the ``A obs`` term of eq. 9) and
    ``W_0 o eps`` (so the final coefficients are ``eps o A`` and the dual norm a row norm).
    """
    spec = p.specs[k]
    assert spec is not None
    j = k - 1
    r = relax[j]
    assert r.slope_gap is not None
    bias = center0 if j == 0 else p.biases[j]
    weight = scaled_w0 if j == 0 else p.weights[j]
    # The first ReLU meets the fixed rows [W_k; -W_k], so the coefficient signs are the weights'.
    const = (r.lower_slope * bias) @ spec.pos_t + spec.bias
    const += (r.upper_slope * bias + r.intercept) @ spec.neg_t
    if 2 * weight.shape[-1] < spec.rows.shape[0]:
        # Few columns after this Linear (the inputs that move): scale W_j, not the 2 n_k rows.
        w_t = weight.mT
        coeff = (w_t * r.upper_slope[:, None, :]) @ spec.neg_t
        coeff += (w_t * r.lower_slope[:, None, :]) @ spec.pos_t
        coeff = coeff.mT
    else:
        coeff = p.ops.mul_into(spec.rows, r.lower_slope[:, None, :], ("crown", k))
        coeff = p.ops.addcmul(coeff, spec.neg, r.slope_gap[:, None, :])
        coeff = p.ops.matmul_into(coeff, weight, ("crown", k, k - 1))
    for j in range(k - 2, -1, -1):
        r = relax[j]
        assert r.slope_gap is not None
        neg = p.ops.clamp_max_into(coeff, 0.0, ("crown-neg", k, j))
        if j == 0:
            # Last ReLU and the first layer in two products, one per line, so the large
            # coefficient array is read, not rewritten: coeff o lower_slope + neg o slope_gap.
            alpha, gap = r.lower_slope, r.slope_gap
            lower_line = p.ops.cat([alpha[:, :, None] * scaled_w0, (alpha * center0)[:, :, None]])
            upper_extra = p.ops.cat(
                [gap[:, :, None] * scaled_w0, (gap * center0 + r.intercept)[:, :, None]]
            )
            folded = coeff @ lower_line
            folded += neg @ upper_extra
            const += folded[..., -1]
            coeff = folded[..., :-1]
        else:
            const += _rowdot(neg, r.intercept)
            coeff *= r.lower_slope[:, None, :]
            coeff = p.ops.addcmul(coeff, neg, r.slope_gap[:, None, :])
            const += coeff @ p.biases[j]
            coeff = p.ops.matmul_into(coeff, p.weights[j], ("crown", k, j))
    return const - _norm(coeff, q, p.ops)


def _fastlin_back_substitute(
    p: _Params, k: int, relax: list[_Relaxation], center0: Array, scaled_w0: Array, q: float
) -> tuple[Array, Array]:
    """Fast-Lin lower and upper bounds of ``z_k`` (``(B, n_k)`` each).

    With one slope for both ReLU lines the coefficients of the lower and the upper bound are the
    same matrix (the paper's ``A``); only the intercepts differ: a negative coefficient takes the
    upper line's intercept into the lower bound, a positive one into the upper bound. So Fast-Lin
    propagates one matrix where CROWN propagates two.
    """
    spec = p.specs[k]
    assert spec is not None
    n = p.weights[k].shape[0]
    j = k - 1
    r = relax[j]
    bias = center0 if j == 0 else p.biases[j]
    weight = scaled_w0 if j == 0 else p.weights[j]
    common = (r.upper_slope * bias) @ p.weights_t[k] + p.biases[k]
    lower = r.intercept @ spec.neg_t[:, :n] + common  # W_k^- columns
    upper = r.intercept @ spec.pos_t[:, :n] + common  # W_k^+ columns
    if 2 * weight.shape[-1] < n:
        coeff = ((weight.mT * r.upper_slope[:, None, :]) @ p.weights_t[k]).mT
    else:
        coeff = p.ops.mul_into(p.weights[k], r.upper_slope[:, None, :], ("fast-lin", k))
        coeff = p.ops.matmul_into(coeff, weight, ("fast-lin", k, k - 1))
    for j in range(k - 2, -1, -1):
        r = relax[j]
        neg_part = _rowdot(p.ops.clamp_max_into(coeff, 0.0, ("fast-lin-neg", k, j)), r.intercept)
        lower += neg_part
        upper -= neg_part
        if j == 0:
            # Last ReLU and the first layer in one product that reads the coefficients once.
            d, t = r.upper_slope, r.intercept
            folded = coeff @ p.ops.cat(
                [d[:, :, None] * scaled_w0, (d * center0)[:, :, None], t[:, :, None]]
            )
            lower += folded[..., -2]
            upper += folded[..., -2] + folded[..., -1]
            coeff = folded[..., :-2]
        else:
            upper += _rowdot(coeff, r.intercept)
            coeff *= r.upper_slope[:, None, :]
            shift = coeff @ p.biases[j]
            coeff = p.ops.matmul_into(coeff, p.weights[j], ("fast-lin", k, j))
            lower += shift
            upper += shift
    radius = _norm(coeff, q, p.ops)
    return lower - radius, upper + radius


def _linear_bounds(
    p: _Params, x0: Array, eps: Array, q: float, adaptive: bool
) -> list[tuple[Array, Array]]:
    """Fast-Lin (``adaptive=False``) or CROWN bounds ``(l_k, u_k)`` of every pre-activation."""
    center0, radius0, scaled_w0 = _first_layer(p, x0, eps, q)
    if x0.shape[0] >= _DROP_EXACT_INPUTS_MIN_BATCH:
        moving = (eps != 0).any(0)
        if not bool(moving.all()):
            if not bool(moving.any()):
                moving[0] = True  # keep one (zero) column: the norms need one
            scaled_w0 = scaled_w0[..., moving]
    bounds = [(center0 - radius0, center0 + radius0)]
    relax: list[_Relaxation] = []
    for k in range(1, len(p.weights)):
        relax.append(_relax(p, *bounds[-1], adaptive))
        if adaptive:
            both = _crown_back_substitute(p, k, relax, center0, scaled_w0, q)
            n = both.shape[1] // 2
            bounds.append((both[:, :n], -both[:, n:]))
        else:
            bounds.append(_fastlin_back_substitute(p, k, relax, center0, scaled_w0, q))
    return bounds


# --------------------------------------------------------------------------------- exact MILP
def exact_q_lower(net: Any, obs: Any, eps: Any, p: float = math.inf) -> np.ndarray:
    """Exact ``min_{s in ball} Q(s, a)`` for every action by mixed-integer programming.

    Big-M encoding of every ReLU with its (float64 CROWN) pre-activation bounds, solved by scipy's
    HiGHS ``milp`` with presolve off (REFERENCE.md: presolve returned a wrong optimum on such
    encodings) and a 1e-9 relative gap. ``p`` in {1, inf}; for p = 1 with vector ``eps`` the
    constraint ``sum_i |s_i - obs_i| / eps_i <= 1`` uses one auxiliary variable per input.
    Exponential in the number of unstable ReLUs: for small networks and balls.
    Returns ``(B, n_actions)`` float64.
    """
    q = _dual(p)
    if q == 2.0:
        raise ValueError("exact_q_lower supports p in {1, inf}; p = 2 is not a linear constraint")
    prepared = prepare(net, dtype=torch.float64)
    params = prepared.numpy_params
    x0, eps_a = _check_inputs(prepared, obs, eps, use_numpy=True)
    eps_a = np.broadcast_to(eps_a, x0.shape)
    layer_bounds = _linear_bounds(params, x0, eps_a, q, adaptive=True)[:-1]
    out = np.empty((x0.shape[0], params.weights[-1].shape[0]))
    for i in range(x0.shape[0]):
        hidden = [(lo[i], hi[i]) for lo, hi in layer_bounds]
        for action in range(out.shape[1]):
            out[i, action] = _milp_minimum(
                params, x0[i], eps_a[i], q == math.inf, hidden, action
            )[0]
    return out


def _milp_minimum(
    params: _Params,
    x0: np.ndarray,
    eps: np.ndarray,
    l1_ball: bool,
    hidden: list[tuple[np.ndarray, np.ndarray]],
    action: int,
) -> tuple[float, np.ndarray]:
    """Minimise Q(s, action) over the ball; returns the minimum and the minimising input."""
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import coo_array

    weights, biases = params.weights, params.biases
    n0 = x0.shape[0]
    lb: list[np.ndarray] = [x0 - eps]
    ub: list[np.ndarray] = [x0 + eps]
    integrality: list[np.ndarray] = [np.zeros(n0)]
    rows, cols, vals, row_lo, row_hi = [], [], [], [], []
    n_rows = 0
    n_vars = n0

    def add_rows(r: np.ndarray, c: np.ndarray, v: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        nonlocal n_rows
        rows.append(r + n_rows)
        cols.append(c)
        vals.append(v)
        row_lo.append(lo)
        row_hi.append(hi)
        n_rows += lo.shape[0]

    idx = np.arange(n0)
    if l1_ball:  # t_i >= |s_i - x0_i| / eps_i, sum t <= 1
        t = n_vars + idx
        lb.append(np.zeros(n0))
        ub.append(np.ones(n0))
        integrality.append(np.zeros(n0))
        n_vars += n0
        r = np.concatenate([idx, idx, n0 + idx, n0 + idx])
        c = np.concatenate([idx, t, idx, t])
        v = np.concatenate([np.ones(n0), -eps, -np.ones(n0), -eps])
        add_rows(r, c, v, np.full(2 * n0, -np.inf), np.concatenate([x0, -x0]))
        add_rows(np.zeros(n0, dtype=int), t, np.ones(n0), np.array([-np.inf]), np.array([1.0]))

    prev = idx  # variable indices of the previous layer's outputs (the input first)
    for (w, b), (lo_z, hi_z) in zip(zip(weights, biases, strict=False), hidden, strict=False):
        n_out, n_in = w.shape
        # Widen the bounds a hair so float rounding cannot cut off a feasible point.
        margin = 1e-9 * (1.0 + np.maximum(np.abs(lo_z), np.abs(hi_z)))
        lo_z, hi_z = lo_z - margin, hi_z + margin
        a = n_vars + np.arange(n_out)  # post-activations
        d = a + n_out  # binaries: 1 = active
        n_vars += 2 * n_out
        lb += [np.zeros(n_out), (lo_z >= 0).astype(float)]
        ub += [np.maximum(hi_z, 0.0), (hi_z > 0).astype(float)]
        integrality += [np.zeros(n_out), np.ones(n_out)]
        out_idx = np.repeat(np.arange(n_out), n_in)
        in_idx = np.tile(prev, n_out)
        flat_w = w.reshape(-1)
        ones = np.ones(n_out)
        # a - W a_prev >= b
        add_rows(
            np.concatenate([np.arange(n_out), out_idx]),
            np.concatenate([a, in_idx]),
            np.concatenate([ones, -flat_w]),
            b,
            np.full(n_out, np.inf),
        )
        # a - u d <= 0
        add_rows(
            np.concatenate([np.arange(n_out)] * 2),
            np.concatenate([a, d]),
            np.concatenate([ones, -hi_z]),
            np.full(n_out, -np.inf),
            np.zeros(n_out),
        )
        # a - W a_prev - l d <= b - l
        add_rows(
            np.concatenate([np.arange(n_out), out_idx, np.arange(n_out)]),
            np.concatenate([a, in_idx, d]),
            np.concatenate([ones, -flat_w, -lo_z]),
            np.full(n_out, -np.inf),
            b - lo_z,
        )
        prev = a
    cost = np.zeros(n_vars)
    cost[prev] = weights[-1][action]
    matrix = coo_array(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(n_rows, n_vars),
    ).tocsr()
    result = milp(
        cost,
        integrality=np.concatenate(integrality),
        bounds=Bounds(np.concatenate(lb), np.concatenate(ub)),
        constraints=LinearConstraint(matrix, np.concatenate(row_lo), np.concatenate(row_hi)),
        options={"presolve": False, "mip_rel_gap": 1e-9},
    )
    if result.status != 0 or result.x is None:
        raise RuntimeError(f"MILP for action {action} failed: {result.message}")
    return float(result.fun + biases[-1][action]), result.x[:n0]
