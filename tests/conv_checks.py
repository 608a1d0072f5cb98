"""Helpers of the conv tests: random Conv2d layers, and dense matrices found without carrl."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import strategies as st
from torch import nn


@st.composite
def conv_cases(draw: st.DrawFn) -> tuple[nn.Conv2d, tuple[int, int, int]]:
    """A random Conv2d and an input shape it accepts (any stride/padding/dilation)."""
    groups = draw(st.sampled_from([1, 1, 1, 2, 3]))
    c, co = groups * draw(st.integers(1, 3)), groups * draw(st.integers(1, 3))
    kh, kw = draw(st.integers(1, 4)), draw(st.integers(1, 4))
    dh, dw = draw(st.integers(1, 2)), draw(st.integers(1, 2))
    mode = draw(st.sampled_from(["zeros", "zeros", "reflect", "replicate", "circular"]))
    same = draw(st.booleans()) and mode == "zeros"
    stride = (1, 1) if same else (draw(st.integers(1, 3)), draw(st.integers(1, 3)))
    h, w = draw(st.integers(dh * (kh - 1) + 1, 9)), draw(st.integers(dw * (kw - 1) + 1, 9))
    if same:
        padding: str | tuple[int, int] = "same"
    else:
        limit = 3 if mode == "zeros" else 1  # reflect needs pad < size: keep every mode legal
        padding = (draw(st.integers(0, min(limit, h - 1))), draw(st.integers(0, min(limit, w - 1))))
    conv = nn.Conv2d(c, co, (kh, kw), stride=stride, padding=padding, dilation=(dh, dw),
                     groups=groups, bias=draw(st.booleans()), padding_mode=mode)
    return conv, (c, h, w)


def probed_layers(net: nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(W, b)]`` found by running each torch layer on unit vectors: no carrl code involved.

    A conv without its bias on ``e_j`` gives column ``j`` exactly (one weight times 1, zeros
    elsewhere); its bias is repeated over the output pixels.
    """
    layers, shape = [], None
    for module in net:
        if isinstance(module, nn.Unflatten):
            shape = tuple(module.unflattened_size)
        elif isinstance(module, nn.Conv2d):
            n = int(np.prod(shape))
            eye = torch.eye(n, dtype=torch.float64).reshape(n, *shape)
            with torch.no_grad():
                out = module._conv_forward(eye, module.weight.double(), None)
            shape = tuple(out.shape[1:])
            bias = module.bias.detach().double().numpy()
            layers.append((out.reshape(n, -1).numpy().T.copy(),
                           np.repeat(bias, int(np.prod(shape[1:])))))
        elif isinstance(module, nn.Linear):
            layers.append((module.weight.detach().double().numpy(),
                           module.bias.detach().double().numpy()))
    return layers
