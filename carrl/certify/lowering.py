"""Convolutional Q-networks as the dense Linear/ReLU stacks every bound technique takes.

Why lowering: IBP, Fast-Lin and CROWN run through one back-substitution kernel on ``(W, b)``
matrices (``carrl.certify.kernel``), and the exact MILP (``carrl.certify.exact``) encodes the same
matrices. A ``Conv2d`` on a fixed input shape *is* such a matrix: each output pixel is the dot
product of its receptive field with the kernel. ``conv_to_dense`` writes that matrix once, when
the network is prepared, by copying each kernel weight into its (output pixel, input pixel)
entry: no arithmetic, so the matrix holds the conv's own float32/float64 numbers and
``W x + b`` differs from ``conv(x)`` only by the order of the sums (``carrl.certify.rounding``).
Every technique then runs unchanged; the ball is over the flattened observation in torch's NCHW
order (``x.reshape(len(x), -1)``), so a per-pixel, per-channel ``eps`` works as for an MLP.

The input shape: a conv's matrix depends on the image it sees. A ``Sequential`` holding a
``Conv2d`` starts with ``nn.Unflatten(1, (C, H, W))``, so it maps the flat observations the ball
holds to Q-values, its input shape is part of the module (and of its cached snapshot), and no
argument has to travel with it through the techniques, the policy and the attacks. SB3 models
need nothing: ``carrl.certify.sb3`` reads the shape from the observation space.

Up to what size dense lowering is right: the MinAtar network (10x10xC images, one 16-channel 3x3
conv, a 128-unit layer) lowers its conv to a ``1024 x 100C`` matrix (Breakout, C = 4: 1024 x 400,
1.6 MB in float32, 9 % non-zero; ``prepare`` lowers and snapshots the whole net in ~40 ms, once);
one ball then costs ~1 ms (IBP), ~5 ms (Fast-Lin), ~9 ms (CROWN) against ~0.3 ms for the torch
forward pass (one thread of a shared 2-core machine). The matrix grows with the square of the pixel
count, ``(C' H' W') x (C H W)``, and so do memory (the snapshot keeps ``W``, ``|W|`` and ``[W;
-W]``: ~5x the matrix) and CROWN's cost (~``2 n_2 n_1 n_0`` multiply-adds for the second layer's
bounds). Measured on HxWx4 inputs with the same net: 8 / 55 / 200 / 714 MB and 10 / 56 / 230 / 900
ms per CROWN ball at H = 10 / 16 / 22 / 30. Dense lowering is the right choice up to about 1e7
entries per conv (~20x20xC images here); ``MAX_ENTRIES`` refuses beyond 2^28. At Atari's 84x84x4
the same conv would be 107,584 x 28,224 (3e9 entries, 11 GB in float32) and NatureCNN's layers
4.5e8 entries with ~7e12 multiply-adds per CROWN ball, because every deeper layer's rows are pushed
through conv1's dense matrix. A structured back-substitution would need: the coefficient rows ``A``
kept as ``(rows, C, H, W)`` tensors and pushed through each conv by its adjoint,
``conv_transpose2d`` (~100x fewer multiply-adds than the dense product at NatureCNN's conv1); the
dual norms ``||eps o A||_q`` taken on those tensors; for the intermediate layers' bounds, whose row
count is the layer's neuron count, each row stored only over its receptive field (auto_LiRPA's
"patches"; it grows by ``k - 1`` pixels per conv); ``|W|`` for IBP as a conv with ``|kernel|``; and
a sparse MILP encoding. This dense path would stay the exact reference to test it against.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

__all__ = ["MAX_ENTRIES", "Lowered", "ObservationScale", "conv_padding", "conv_to_dense",
           "lower"]

MAX_ENTRIES = 1 << 28
"""Refuse a dense conv matrix with more entries than this (1 GiB in float32): see above."""

Shape = tuple[int, ...]


class ObservationScale(nn.Module):
    """``x / divisor``: SB3's image preprocessing (``obs.float() / 255``) as a layer.

    Allowed only first (after an ``Unflatten``): the bounds do not fold it into the weights but
    map the ball through it (``PreparedNet.input_divisor``), exact for every ``p`` because a
    diagonal map scales each offset and its radius alike.

    :param divisor: the positive number observations are divided by.
    """

    def __init__(self, divisor: float) -> None:
        super().__init__()
        if not divisor > 0:
            raise ValueError(f"divisor must be > 0, got {divisor}")
        self.divisor = float(divisor)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x / divisor`` as a float tensor.

        :param x: observations.
        """
        return x.float() / self.divisor if not x.is_floating_point() else x / self.divisor

    def extra_repr(self) -> str:
        return f"divisor={self.divisor:g}"


@dataclass(frozen=True)
class LoweredLayer:
    """One affine layer: ``weight`` ``(n_k, n_{k-1})`` and ``bias`` on flat vectors.

    For a ``Linear`` they are detached views of its parameters; for a ``Conv2d`` its dense
    matrix (``conv_to_dense``). ``index`` and ``module`` name the layer in error messages.
    """

    index: int
    module: nn.Module
    weight: torch.Tensor
    bias: torch.Tensor


@dataclass(frozen=True)
class Lowered:
    """A network as ``z_k = W_k a_{k-1} + b_k``, ``a_k = relu(z_k)`` on ``x / input_divisor``.

    ``in_shape`` is the observation's ``(C, H, W)`` where an ``Unflatten`` gave it (None: flat).
    """

    layers: tuple[LoweredLayer, ...]
    input_divisor: float | None
    in_shape: Shape | None


# --------------------------------------------------------------------------------- Conv2d
def conv_padding(conv: nn.Conv2d) -> tuple[int, int, int, int]:
    """``(top, bottom, left, right)`` padding of ``conv``, as torch applies it.

    Integer padding is symmetric; ``"valid"`` is none; ``"same"`` pads ``d (k - 1)`` in total per
    axis, ``total // 2`` before and the rest after (torch's rule for every padding mode).

    :param conv: the layer.
    """
    if isinstance(conv.padding, str):
        if conv.padding == "valid":
            return 0, 0, 0, 0
        pads = []
        for d, k in zip(conv.dilation, conv.kernel_size, strict=True):
            total = d * (k - 1)
            pads += [total // 2, total - total // 2]
        return pads[0], pads[1], pads[2], pads[3]
    ph, pw = conv.padding
    return ph, ph, pw, pw


def _source_index(idx: np.ndarray, n: int, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Padded coordinates (``-pad .. n + pad - 1``) as input coordinates, and which are real.

    ``zeros``: outside coordinates read 0 (masked out); ``reflect`` mirrors without repeating
    the edge, ``replicate`` clamps, ``circular`` wraps (torch's ``F.pad`` modes).
    """
    inside = (idx >= 0) & (idx < n)
    if mode == "zeros":
        return np.clip(idx, 0, n - 1), inside
    if mode == "reflect":
        idx = np.abs(idx)
        idx = np.where(idx > n - 1, 2 * (n - 1) - idx, idx)
    elif mode == "replicate":
        idx = np.clip(idx, 0, n - 1)
    elif mode == "circular":
        idx = np.mod(idx, n)
    else:
        raise ValueError(f"unknown padding_mode {mode!r}")
    return idx, np.ones_like(inside)


def conv_to_dense(conv: nn.Conv2d, in_shape: Shape,
                  max_entries: int = MAX_ENTRIES) -> tuple[np.ndarray, np.ndarray, Shape]:
    """The dense matrix, bias and output shape of ``conv`` on ``(C, H, W)`` inputs.

    ``W @ x.reshape(-1) + b == conv(x[None]).reshape(-1)`` up to summation order, in the conv's
    dtype, for any stride, padding (ints, ``"same"``, ``"valid"``), dilation, groups and padding
    mode. The entries are copies of the kernel's weights; only where a non-zero padding mode
    folds two taps onto one input pixel (tiny inputs) are two weights added.

    :param conv: the layer (its current weights are copied).
    :param in_shape: ``(C, H, W)`` of one input.
    :param max_entries: refuse (``ValueError``) a larger matrix; see the module docstring.
    """
    if not isinstance(conv, nn.Conv2d):
        raise TypeError(f"expected an nn.Conv2d, got {type(conv).__name__}")
    if len(in_shape) != 3:
        raise ValueError(f"in_shape must be (C, H, W), got {in_shape}")
    c, h, w = (int(v) for v in in_shape)
    if c != conv.in_channels:
        raise ValueError(f"{conv} expects {conv.in_channels} input channels, the input has {c}")
    (kh, kw), (sh, sw), (dh, dw) = conv.kernel_size, conv.stride, conv.dilation
    top, bottom, left, right = conv_padding(conv)
    ho = (h + top + bottom - dh * (kh - 1) - 1) // sh + 1
    wo = (w + left + right - dw * (kw - 1) - 1) // sw + 1
    if ho <= 0 or wo <= 0:
        raise ValueError(f"{conv} on a {tuple(in_shape)} input has an empty output")
    co, groups = conv.out_channels, conv.groups
    rows, cols = co * ho * wo, c * h * w
    if rows * cols > max_entries:
        raise ValueError(
            f"{conv} on {tuple(in_shape)} would be a dense {rows} x {cols} matrix "
            f"({rows * cols:.3g} entries > max_entries = {max_entries:.3g}): too large for "
            "dense lowering (see carrl.certify.lowering on structured back-substitution)")
    weight = conv.weight.detach().cpu().numpy()  # (co, c / groups, kh, kw)
    cig = c // groups
    # Every (output channel, output row, output col, input channel in group, tap row, tap col).
    o_c, o_y, o_x, i_c, t_y, t_x = np.meshgrid(
        np.arange(co), np.arange(ho), np.arange(wo), np.arange(cig), np.arange(kh),
        np.arange(kw), indexing="ij", sparse=True)
    src_y, ok_y = _source_index(o_y * sh - top + t_y * dh, h, conv.padding_mode)
    src_x, ok_x = _source_index(o_x * sw - left + t_x * dw, w, conv.padding_mode)
    channel = (o_c // (co // groups)) * cig + i_c
    shape = (co, ho, wo, cig, kh, kw)
    keep = np.broadcast_to(ok_y & ok_x, shape)
    row = np.broadcast_to((o_c * ho + o_y) * wo + o_x, shape)[keep]
    col = np.broadcast_to((channel * h + src_y) * w + src_x, shape)[keep]
    value = np.broadcast_to(weight[o_c, i_c, t_y, t_x], shape)[keep]
    dense = np.zeros((rows, cols), dtype=weight.dtype)
    if conv.padding_mode == "zeros":  # distinct taps read distinct pixels: plain copies
        dense[row, col] = value
    else:
        np.add.at(dense, (row, col), value)
    if conv.bias is None:
        bias = np.zeros(rows, dtype=weight.dtype)
    else:
        bias = np.repeat(conv.bias.detach().cpu().numpy(), ho * wo)
    return dense, bias, (co, ho, wo)


# --------------------------------------------------------------------------------- sequences
def _unsupported(index: int, module: nn.Module) -> TypeError:
    why = {
        nn.MaxPool2d: "a max is not affine (it would need its own relaxation)",
        nn.AvgPool2d: "pooling is not lowered (average pooling is linear and could be)",
        nn.AdaptiveAvgPool2d: "pooling is not lowered",
        nn.AdaptiveMaxPool2d: "a max is not affine",
        nn.BatchNorm1d: "fold it into the preceding layer first (eval-mode BatchNorm is affine)",
        nn.BatchNorm2d: "fold it into the preceding conv first (eval-mode BatchNorm is affine)",
        nn.MultiheadAttention: "attention multiplies inputs together: not piecewise linear",
        nn.Sequential: "flatten nested Sequentials into one",
    }
    reason = next((r for cls, r in why.items() if isinstance(module, cls)),
                  "only Linear, Conv2d, ReLU, Flatten, Unflatten, Identity and eval-mode "
                  "Dropout can be bounded")
    return TypeError(f"unsupported layer {index}: {type(module).__name__} ({reason})")


def _check_no_hooks(index: int, module: nn.Module) -> None:
    """Hooks change what ``forward`` returns: refuse them rather than bound another function."""
    if module._forward_hooks or module._forward_pre_hooks:
        raise TypeError(f"layer {index} ({type(module).__name__}) has forward hooks: the bounds "
                        "would not be of the function the module computes")


def _linear(index: int, module: nn.Linear, shape: Shape | None) -> LoweredLayer:
    if shape is not None and len(shape) != 1:
        raise TypeError(f"layer {index}: Linear on a {shape} tensor acts on its last axis only; "
                        "put an nn.Flatten() before it")
    if shape is not None and shape[0] != module.in_features:
        raise ValueError(f"layer {index}: {module} gets {shape[0]} inputs")
    bias = module.bias if module.bias is not None else torch.zeros(module.out_features)
    return LoweredLayer(index, module, module.weight.detach(), bias.detach())


def _conv(index: int, module: nn.Conv2d, shape: Shape | None,
          max_entries: int) -> tuple[LoweredLayer, Shape]:
    if shape is None:
        raise TypeError(
            f"layer {index}: a Conv2d needs its input's (C, H, W): start the Sequential with "
            "nn.Unflatten(1, (C, H, W)), so that it maps flat observations (NCHW order, the "
            "ball's) to Q-values; SB3 models get the shape from their observation space")
    if len(shape) != 3:
        raise TypeError(f"layer {index}: Conv2d on an input of shape {shape}; it needs "
                        "(C, H, W) (an nn.Unflatten before it)")
    weight, bias, out = conv_to_dense(module, shape, max_entries)
    return LoweredLayer(index, module, torch.from_numpy(weight), torch.from_numpy(bias)), out


def lower(modules: Iterable[nn.Module], max_entries: int = MAX_ENTRIES) -> Lowered:
    """Validate a layer sequence and lower it to affine layers with a ReLU between each two.

    Rules: every ReLU follows an affine layer (``Linear`` or ``Conv2d``), two affine layers
    need a ReLU between them (composing them would round), the last layer is affine.
    ``Flatten`` (``start_dim=1, end_dim=-1``), ``Unflatten(1, shape)``, ``Identity`` and
    ``Dropout`` in eval mode change no number of the flat vector; an ``ObservationScale`` may
    come first. Anything else raises ``TypeError`` naming the layer and why.

    :param modules: the layers, e.g. an ``nn.Sequential``.
    :param max_entries: the largest dense conv matrix allowed (``conv_to_dense``).
    """
    shape: Shape | None = None  # None: a flat vector of a size not yet known
    in_shape: Shape | None = None
    divisor: float | None = None
    layers: list[LoweredLayer] = []
    expect_affine = True
    for index, module in enumerate(modules):
        _check_no_hooks(index, module)
        if isinstance(module, nn.Linear):
            if not expect_affine:
                raise TypeError(f"layer {index}: two Linear/Conv2d layers without a ReLU "
                                "between them")
            layers.append(_linear(index, module, shape))
            shape, expect_affine = (module.out_features,), False
        elif isinstance(module, nn.Conv2d):
            if not expect_affine:
                raise TypeError(f"layer {index}: two Linear/Conv2d layers without a ReLU "
                                "between them")
            layer, shape = _conv(index, module, shape, max_entries)
            layers.append(layer)
            expect_affine = False
        elif isinstance(module, nn.ReLU):
            if expect_affine:
                raise TypeError(f"layer {index}: ReLU must follow a Linear or Conv2d layer")
            expect_affine = True
        elif isinstance(module, nn.Flatten):
            if (module.start_dim, module.end_dim) != (1, -1):
                raise TypeError(f"layer {index}: only Flatten(start_dim=1, end_dim=-1) can be "
                                "bounded")
            shape = None if shape is None else (int(np.prod(shape)),)
        elif isinstance(module, nn.Unflatten):
            new = tuple(int(v) for v in module.unflattened_size)
            if module.dim != 1 or (shape is not None and (len(shape) != 1
                                                          or shape[0] != int(np.prod(new)))):
                raise TypeError(f"layer {index}: {module} must unflatten dim 1 of a flat "
                                f"vector of {int(np.prod(new))} numbers (got shape {shape})")
            if not layers:
                in_shape = new
            shape = new
        elif isinstance(module, ObservationScale):
            if layers or divisor is not None:
                raise TypeError(f"layer {index}: an ObservationScale may only come first")
            divisor = module.divisor
        elif isinstance(module, nn.Identity):
            continue
        elif isinstance(module, nn.Dropout):
            if module.training:
                raise TypeError(f"layer {index}: {type(module).__name__} in training mode is "
                                "random; call .eval() first")
        else:
            raise _unsupported(index, module)
    if not layers:
        raise TypeError("the network has no Linear layer")
    if expect_affine:
        raise TypeError("the network ends with a ReLU; the Q-value layer must be Linear")
    return Lowered(tuple(layers), divisor, in_shape)
