"""Convert the networks users hand us into the plain shapes the math works on.

Bounds, attacks and the CARRL policy accept a ``torch.nn.Sequential`` of ``Linear``/``ReLU``
(``Flatten`` allowed), an SB3 ``DQN`` model, or its ``QNetwork``. They are converted here, at the
edge, once: ``q_network`` gives the torch module to evaluate and differentiate,
``linear_modules`` the validated ``Linear`` layers and ``linear_relu_layers`` the ``(W, b)`` list
that bound propagation works on.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

__all__ = ["q_network", "linear_modules", "linear_relu_layers"]


def q_network(net: Any) -> nn.Sequential:
    """Return the ``nn.Sequential`` that maps observations to Q-values.

    Accepts an ``nn.Sequential``, an SB3 ``DQN`` (``model.q_net.q_net``) or an SB3 ``QNetwork``
    (``q_net.q_net``). SB3's feature extractor for ``MlpPolicy`` is a plain ``Flatten``, so the
    inner ``q_net`` sees the raw observation.
    """
    if isinstance(net, nn.Sequential):
        return net
    policy_q_net = getattr(net, "q_net", None)  # DQN model -> QNetwork, QNetwork -> Sequential
    if isinstance(policy_q_net, nn.Sequential):
        _check_flatten_extractor(net)
        return policy_q_net
    if policy_q_net is not None and isinstance(getattr(policy_q_net, "q_net", None), nn.Sequential):
        _check_flatten_extractor(policy_q_net)
        return policy_q_net.q_net
    raise TypeError(
        f"expected a torch.nn.Sequential, an SB3 DQN or its QNetwork, got {type(net).__name__}"
    )


def _check_flatten_extractor(q_net_module: Any) -> None:
    extractor = getattr(q_net_module, "features_extractor", None)
    if extractor is None:
        return
    inner = getattr(extractor, "flatten", None)
    children = list(extractor.children())
    if not (isinstance(inner, nn.Flatten) and len(children) == 1):
        raise TypeError(
            f"unsupported SB3 features extractor {type(extractor).__name__}: "
            "only MlpPolicy's FlattenExtractor can be bounded"
        )


def linear_modules(net: Any) -> list[tuple[int, nn.Linear]]:
    """The ``Linear`` layers of an alternating Linear/ReLU network, with their index in it.

    A ReLU is implied between consecutive Linear layers and none after the last. ``Flatten`` layers
    are skipped (inputs are already flat vectors). Any other layer raises ``TypeError`` naming it.
    The index (position in the ``nn.Sequential``) lets errors name the layer they are about.
    """
    seq = q_network(net)
    linears: list[tuple[int, nn.Linear]] = []
    expect_linear = True
    for index, module in enumerate(seq):
        if isinstance(module, nn.Flatten):
            continue
        if isinstance(module, nn.Linear):
            if not expect_linear:
                raise TypeError(f"layer {index}: two Linear layers without a ReLU between them")
            linears.append((index, module))
            expect_linear = False
        elif isinstance(module, nn.ReLU):
            if expect_linear:
                raise TypeError(f"layer {index}: ReLU must follow a Linear layer")
            expect_linear = True
        else:
            raise TypeError(
                f"unsupported layer {index}: {type(module).__name__} "
                "(only Linear, ReLU and Flatten can be bounded)"
            )
    if not linears:
        raise TypeError("the network has no Linear layer")
    if expect_linear:
        raise TypeError("the network ends with a ReLU; the Q-value layer must be Linear")
    return linears


def linear_relu_layers(net: Any) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Extract ``[(W1, b1), ..., (Wm, bm)]`` from an alternating Linear/ReLU network.

    The structure rules are ``linear_modules``'. The tensors are detached views of the network's
    parameters (a Linear without bias gets a zero bias).
    """
    layers = []
    for _, module in linear_modules(net):
        bias = module.bias if module.bias is not None else torch.zeros(module.out_features)
        layers.append((module.weight.detach(), bias.detach()))
    return layers
