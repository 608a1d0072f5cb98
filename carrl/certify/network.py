"""The networks the math works on: converted at the edge, snapshotted once.

Bounds, attacks and the CARRL policy accept a ``torch.nn.Sequential`` of ``Linear``/``Conv2d``
layers with ``ReLU`` s between (``Flatten`` allowed; a conv net starts with
``nn.Unflatten(1, (C, H, W))``: ``carrl.certify.lowering``), an SB3 ``DQN`` model, or its
``QNetwork`` (``carrl.certify.sb3``). They are converted here, once: ``q_network`` gives the torch
module of flat observations to evaluate and differentiate, ``lowered`` the validated affine
layers (a conv as its dense matrix) and ``linear_relu_layers`` the ``(W, b)`` list; ``prepare``
makes the ``PreparedNet``, a read-only numpy snapshot of the weights in the arrays the bounds
use, cached per module and re-made whenever the module's parameters change, so a network trained
further or ``load_state_dict``-ed is never bounded with its old weights.

Why numpy: at batch 1 (the CARRL policy bounds one observation per step) a numpy operation costs
about a microsecond where a torch one costs several, and at large batches numpy's products were
as fast as torch's here.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from carrl.certify.lowering import Lowered, lower
from carrl.certify.sb3 import sb3_q_network

__all__ = [
    "PreparedNet",
    "linear_relu_layers",
    "lowered",
    "prepare",
    "q_network",
]


def q_network(net: Any) -> nn.Sequential:
    """Return the ``nn.Sequential`` that maps (flat) observations to Q-values.

    Accepts an ``nn.Sequential``, an SB3 ``DQN`` or its ``QNetwork``. For SB3's ``MlpPolicy`` on
    observations it does not scale that is ``model.q_net.q_net`` (the ``FlattenExtractor`` is the
    identity on flat vectors); otherwise a ``Sequential`` of the model's own layers with SB3's
    preprocessing and the image shape made explicit (``carrl.certify.sb3``).

    :param net: the network or SB3 model.
    """
    if isinstance(net, nn.Sequential):
        return net
    policy_q_net = getattr(net, "q_net", None)  # DQN model -> QNetwork, QNetwork -> Sequential
    if isinstance(policy_q_net, nn.Sequential):
        return _sb3_or_head(net)
    if policy_q_net is not None and isinstance(getattr(policy_q_net, "q_net", None), nn.Sequential):
        return _sb3_or_head(policy_q_net)
    raise TypeError(
        f"expected a torch.nn.Sequential, an SB3 DQN or its QNetwork, got {type(net).__name__}"
    )


def _sb3_or_head(q_net_module: Any) -> nn.Sequential:
    if getattr(q_net_module, "features_extractor", None) is None:
        return q_net_module.q_net  # no extractor: the head sees the observation
    return sb3_q_network(q_net_module)


def lowered(net: Any) -> Lowered:
    """The network's affine layers, validated (``carrl.certify.lowering.lower``).

    :param net: anything ``q_network`` accepts.
    """
    return lower(q_network(net))


def linear_relu_layers(net: Any) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Extract ``[(W1, b1), ..., (Wm, bm)]`` from an alternating affine/ReLU network.

    The structure rules are ``carrl.certify.lowering.lower``'s. For a ``Linear`` the tensors are
    detached views of its parameters (a Linear without bias gets a zero bias), for a ``Conv2d``
    its dense matrix on flat vectors. An ``ObservationScale`` (SB3's ``/ 255``) is not in them:
    the layers act on ``x / input_divisor`` (``prepare(net).input_divisor``).

    :param net: anything ``q_network`` accepts.
    """
    return [(layer.weight, layer.bias) for layer in lowered(net).layers]


_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


# From this batch size on, memory traffic outweighs numpy's per-operation cost (about a
# microsecond): exact inputs are dropped and narrow products reassociated (see _substitute).
LARGE_BATCH = 16


# Large batches are bounded in chunks whose back-substitution arrays (at most 2 n_k n_{k-1} numbers
# per ball) stay within this many bytes. glibc hands freed multi-megabyte blocks back to the OS
# and fresh ones cost page faults: at 1024 balls of the paper's network CROWN took 1,700 faults
# and 11.8 ms per call in one pass, none and 8.2 ms in two passes of 512 (CPU time, one thread).
# Since CROWN's first step takes two half-size products, four passes of 256 (float32) run 2-14 %
# faster than two of 512 (measured at 1024 balls, interleaved runs; float64: 128 as fast as 256).
_CHUNK_BYTES = 1 << 23


# --------------------------------------------------------------------------------- the network
@dataclass(frozen=True, eq=False)
class PreparedNet:
    """A read-only snapshot of a Linear/ReLU network's weights in the arrays the bounds use.

    Indexed as in the paper: ``W[k]``, ``b[k]`` are ``W^(k)``, ``b^(k)`` for ``k = 1..m``
    (``W[0]`` and ``b[0]`` are ``None``). ``prepare(module)`` caches one per module and re-makes
    it when the module's parameters change; a ``PreparedNet`` handed around by itself stays what
    it was when made. Conv layers are in it as their dense matrices (``carrl.certify.lowering``).

    Observations and balls are in the observation's units: where ``input_divisor`` is set (SB3's
    image scaling), ``forward``, ``magnitude``, ``torch_forward`` and the techniques divide the
    observation, and a ball's center and radii, by it before the first layer. A diagonal map sends
    ``Ball(c, eps, p)`` onto ``Ball(c / d, eps / d, p)`` exactly for every ``p`` and leaves the
    weights the network's own (folding ``1 / d`` into ``W^(1)`` would round every weight); its one
    float64 rounding lies inside the rounding margin's allowance for converting the ball.
    """

    W: tuple[np.ndarray | None, ...]
    b: tuple[np.ndarray | None, ...]
    abs_W: tuple[np.ndarray | None, ...]  # |W^(k)|: IBP's radii
    W_both: tuple[np.ndarray | None, ...]  # [W^(k); -W^(k)]: CROWN bounds both ways as lower bounds
    b_both: tuple[np.ndarray | None, ...]  # [b^(k); -b^(k)]
    chunk: int  # balls per pass (see _CHUNK_BYTES)
    abs_chain: np.ndarray  # |W^(m)| ... |W^(1)|, (n_m, n_0) float64: magnitudes (rounding)
    abs_offset: np.ndarray  # sum_k |W^(m)| ... |W^(k+1)| |b^(k)|, (n_m,) float64
    input_divisor: float | None = None  # the layers see observation / input_divisor (SB3's 255)
    in_shape: tuple[int, ...] | None = None  # one observation's (C, H, W) where known
    _derived: dict[Any, Any] = field(default_factory=dict, repr=False)  # see derived()

    @property
    def depth(self) -> int:
        """``m``, the number of Linear layers."""
        return len(self.W) - 1

    @property
    def n_inputs(self) -> int:
        return int(self.W[1].shape[1])

    @property
    def n_outputs(self) -> int:
        return int(self.W[-1].shape[0])

    @property
    def dtype(self) -> torch.dtype:
        return torch.float64 if self.W[1].dtype == np.float64 else torch.float32

    @property
    def weights(self) -> tuple[np.ndarray, ...]:
        """``(W^(1), ..., W^(m))``, each ``(n_k, n_{k-1})``."""
        return self.W[1:]

    @property
    def biases(self) -> tuple[np.ndarray, ...]:
        """``(b^(1), ..., b^(m))``."""
        return self.b[1:]

    @property
    def fan_ins(self) -> tuple[int, ...]:
        """``(n_0, ..., n_{m-1})``: the length of every layer's dot products."""
        return tuple(int(w.shape[1]) for w in self.weights)

    def magnitude(self, center: np.ndarray, eps: np.ndarray | float = 0.0) -> np.ndarray:
        """``mu`` ``(B, n_m)``: the absolute-weight network on ``|center| + eps`` (float64).

        Bounds the magnitude of every term of every dot product a forward pass or a bound
        computation at any point of the box ``|s - center| <= eps`` makes
        (``carrl.certify.rounding``).

        :param center: ``(B, n_0)`` box centres.
        :param eps: the box's half-widths (a scalar or broadcastable to ``center``).
        """
        return self._magnitude_rows(center, eps).T

    def peak_magnitude(self, center: np.ndarray, eps: np.ndarray | float = 0.0) -> np.ndarray:
        """``max_a mu_a`` ``(B,)``: ``magnitude``'s largest output per box (float64).

        The products are made as ``(n_m, B)``, so the maximum runs over contiguous rows: about
        three times faster than over the ``(B, n_m)`` layout on a ``(1024, 11)`` batch.

        :param center: ``(B, n_0)`` box centres.
        :param eps: the box's half-widths (a scalar or broadcastable to ``center``).
        """
        return np.maximum.reduce(self._magnitude_rows(center, eps), axis=0)

    def _magnitude_rows(self, center: np.ndarray, eps: np.ndarray | float) -> np.ndarray:
        """``magnitude`` transposed, ``(n_m, B)``, as the products make it."""
        size = np.abs(center) + eps
        if self.input_divisor is not None:
            size = size / self.input_divisor
        return self.abs_chain @ size.T + self.abs_offset[:, None]

    def forward(self, x: np.ndarray) -> np.ndarray:
        """The Q-values ``(B, n_m)`` of observations ``x`` ``(B, n_0)``, in the snapshot's dtype.

        numpy on the snapshot: at batch 1 about a microsecond per layer, several times cheaper
        than a torch forward pass.

        :param x: ``(B, n_0)`` observations.
        """
        if self.input_divisor is not None:
            x = np.asarray(x, dtype=np.float64) / self.input_divisor
        a = np.asarray(x, dtype=self.W[1].dtype)
        for k in range(1, self.depth):
            a = np.maximum(a @ self.W[k].T + self.b[k], 0)
        return a @ self.W[-1].T + self.b[-1]

    def derived(self, key: Any, make: Callable[[], Any]) -> Any:
        """``make()``, made once per snapshot and ``key``: arrays computed from the weights.

        The snapshot never changes, so what is computed from it is kept with it (torch copies
        for attacks, the products of a layer's rows with the next weights for the bounds).

        :param key: what is derived (hashable, unique per kind of array).
        :param make: computes it from the snapshot.
        """
        value = self._derived.get(key)
        if value is None:
            value = self._derived[key] = make()
        return value

    def torch_forward(self, x: torch.Tensor) -> torch.Tensor:
        """The Q-values of ``x`` in torch, differentiable in ``x`` (attacks), snapshot's dtype.

        :param x: ``(B, n_0)`` observations in the snapshot's dtype.
        """
        layers = self.derived("torch layers", lambda: [
            (torch.from_numpy(w.copy()), torch.from_numpy(b.copy()))
            for w, b in zip(self.weights, self.biases, strict=True)])
        a = x if self.input_divisor is None else x / self.input_divisor
        for k, (w, b) in enumerate(layers):
            a = torch.nn.functional.linear(a, w, b)
            if k < len(layers) - 1:
                a = torch.relu(a)
        return a


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.flags.writeable = False
    return array


def _abs_chain(weights: list[np.ndarray], biases: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    """``|W^(m)| ... |W^(1)|`` and ``sum_k |W^(m)| ... |W^(k+1)| |b^(k)|`` in float64."""
    chain = np.abs(weights[0].astype(np.float64))
    offset = np.abs(biases[0].astype(np.float64))
    for w, b in zip(weights[1:], biases[1:], strict=True):
        aw = np.abs(w.astype(np.float64))
        chain, offset = aw @ chain, aw @ offset + np.abs(b.astype(np.float64))
    return _frozen(chain), _frozen(offset)


def _from_arrays(weights: list[np.ndarray], biases: list[np.ndarray],
                 input_divisor: float | None = None,
                 in_shape: tuple[int, ...] | None = None) -> PreparedNet:
    abs_chain, abs_offset = _abs_chain(weights, biases)
    return PreparedNet(
        W=(None, *(_frozen(w) for w in weights)),
        b=(None, *(_frozen(b) for b in biases)),
        abs_W=(None, *(_frozen(np.abs(w)) for w in weights)),
        W_both=(None, *(_frozen(np.concatenate([w, -w])) for w in weights)),
        b_both=(None, *(_frozen(np.concatenate([b, -b])) for b in biases)),
        chunk=max(LARGE_BATCH, _CHUNK_BYTES // max(2 * w.size * w.itemsize for w in weights)),
        abs_chain=abs_chain,
        abs_offset=abs_offset,
        input_divisor=input_divisor,
        in_shape=in_shape,
    )


def _snapshot(seq: nn.Sequential, dtype: torch.dtype | None) -> PreparedNet:
    """Copy the weights out of ``seq`` as ``dtype``; ``ValueError`` naming a non-finite layer."""
    low = lower(seq)
    if dtype is None:
        dtype = low.layers[0].weight.dtype
    if dtype not in _NUMPY_DTYPES:
        raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    weights, biases = [], []
    for layer in low.layers:
        for name, tensor in (("weight", layer.weight), ("bias", layer.bias)):
            array = tensor.detach().to(device="cpu", dtype=dtype).numpy().copy()
            if not np.isfinite(array).all():
                raise ValueError(
                    f"layer {layer.index} ({layer.module}) has a {name} with NaN or inf entries"
                    + (f" (in {dtype})" if dtype != tensor.dtype else "")
                    + ": a bound through it would be NaN"
                )
            (weights if name == "weight" else biases).append(array)
    return _from_arrays(weights, biases, low.input_divisor, low.in_shape)


def _state(seq: nn.Sequential) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
    """What a snapshot of ``seq`` depends on, and the objects whose ids that key holds.

    The modules, and for each Linear and Conv2d its weight and bias tensors with their
    ``_version`` (bumped by every in-place write: optimizer steps, ``load_state_dict``) and data
    pointer (changed by ``.to()``, ``.double()``, ``param.data = ...``); for a Dropout its mode.
    The objects are kept alive with the entry, so an id in the key cannot be reused by a new
    object. Writes through ``param.data`` bypass the version counter (as they bypass autograd):
    call ``prepare`` on a fresh module after them.
    """
    key: list[Any] = []
    keep: list[Any] = []
    for module in seq:
        key.append(id(module))
        keep.append(module)
        if isinstance(module, _WEIGHTED):
            for tensor in (module.weight, module.bias):
                if tensor is None:
                    key.append(None)
                else:
                    key += (id(tensor), tensor._version, tensor.data_ptr())
                    keep.append(tensor)
        elif isinstance(module, nn.Dropout):
            key.append(module.training)  # a snapshot made in eval mode is not the train-mode net
    return tuple(key), tuple(keep)


_WEIGHTED = (nn.Linear, nn.Conv2d)


@dataclass(eq=False)
class _Entry:
    key: tuple[Any, ...]
    keep: tuple[Any, ...]
    by_dtype: dict[torch.dtype | None, PreparedNet] = field(default_factory=dict)


_PREPARED: weakref.WeakKeyDictionary[nn.Module, _Entry] = weakref.WeakKeyDictionary()


def prepare(net: Any, dtype: torch.dtype | None = None) -> PreparedNet:
    """The network's ``(W, b)`` arrays, made once per module and weight state.

    ``net``: anything ``carrl.certify.network.q_network`` accepts, or a ``PreparedNet`` (returned as
    is when the dtype matches). ``dtype`` (``torch.float32`` or ``torch.float64``) defaults to the
    network's parameter dtype; the bounds are computed in it. The snapshot is cached per module and
    re-made when a parameter was replaced, converted or written in place since. Raises
    ``ValueError`` naming the layer if a weight or bias is NaN or infinite.

    :param net: anything ``q_network`` accepts, or a ``PreparedNet``.
    :param dtype: ``torch.float32`` or ``torch.float64`` (None: the network's).
    """
    if isinstance(net, PreparedNet):
        if dtype is None or dtype == net.dtype:
            return net
        if dtype not in _NUMPY_DTYPES:
            raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        to = _NUMPY_DTYPES[dtype]
        return _from_arrays([w.astype(to) for w in net.weights], [b.astype(to) for b in net.biases],
                            net.input_divisor, net.in_shape)
    seq = q_network(net)
    key, keep = _state(seq)
    entry = _PREPARED.get(seq)
    if entry is None or entry.key != key:
        entry = _Entry(key, keep)
        _PREPARED[seq] = entry
    prepared = entry.by_dtype.get(dtype)
    if prepared is None:
        prepared = _snapshot(seq, dtype)
        entry.by_dtype[dtype] = entry.by_dtype[prepared.dtype] = prepared
    return prepared
