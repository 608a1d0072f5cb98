"""The function an SB3 DQN's ``q_net`` computes, as one ``nn.Sequential`` the bounds accept.

SB3's ``QNetwork.forward(obs)`` is ``q_net(features_extractor(preprocess_obs(obs)))``.
``preprocess_obs`` casts a ``Box`` observation to float and divides it by 255 when the space is
an image (``uint8``, bounds exactly [0, 255], ``normalize_images``); a ``MultiBinary`` one is
only cast. That division becomes an ``ObservationScale`` layer, which the bounds apply to the ball
rather than fold into the weights (``carrl.certify.lowering``). ``Discrete`` and
``MultiDiscrete`` observations are one-hot encoded, which is not affine in the observation (a
ball around an integer index means nothing), and ``Dict`` ones need a ball per key: all three
are refused. The features extractor may be ``FlattenExtractor`` (``MlpPolicy``), ``NatureCNN``
(``CnnPolicy``) or a subclass of either that keeps its ``forward``: any other ``forward`` is
arbitrary Python whose function the layers alone do not say.

SB3's classes are looked up in ``sys.modules``: an SB3 model exists only once SB3 is imported,
so ``import carrl.certify`` does not pay for importing SB3 (about two seconds here).
"""

from __future__ import annotations

import sys
import weakref
from collections.abc import Iterator
from typing import Any

from torch import nn

from carrl.certify.lowering import ObservationScale

__all__ = ["sb3_q_network"]

_COMPOSED: weakref.WeakKeyDictionary[nn.Module, tuple[tuple[Any, ...], nn.Sequential]] = (
    weakref.WeakKeyDictionary())


def _sb3(module: str, name: str) -> Any:
    loaded = sys.modules.get(module)
    return None if loaded is None else getattr(loaded, name, None)


def _leaves(module: nn.Module) -> Iterator[nn.Module]:
    """The layers of ``module`` in order, nested plain ``nn.Sequential`` s opened."""
    if type(module) is nn.Sequential:
        if module._forward_hooks or module._forward_pre_hooks:
            raise TypeError("an nn.Sequential inside the SB3 network has forward hooks")
        for child in module:
            yield from _leaves(child)
    else:
        yield module


def _divisor(space: Any, normalize_images: bool) -> float | None:
    """What ``preprocess_obs`` divides observations of ``space`` by (None: a float cast only)."""
    gym_spaces = sys.modules.get("gymnasium.spaces")
    is_image_space = _sb3("stable_baselines3.common.preprocessing", "is_image_space")
    if gym_spaces is not None and isinstance(space, gym_spaces.Box):
        return 255.0 if normalize_images and is_image_space(space) else None
    if gym_spaces is not None and isinstance(space, gym_spaces.MultiBinary):
        return None
    if gym_spaces is not None and isinstance(space, gym_spaces.Discrete | gym_spaces.MultiDiscrete):
        raise TypeError(
            f"observation space {space}: SB3 one-hot encodes it, which is not affine in the "
            "observation (a ball around an integer index means nothing); bound the network on "
            "the one-hot vector instead (an nn.Sequential of its layers)")
    raise TypeError(f"observation space {type(space).__name__} cannot be bounded: only Box and "
                    "MultiBinary observations are affine after SB3's preprocessing")


def _extractor_layers(qnet: Any) -> tuple[list[nn.Module], bool]:
    """The extractor's layers, and whether it is a plain flatten (then it adds no layer)."""
    extractor = qnet.features_extractor
    if extractor._forward_hooks or extractor._forward_pre_hooks:
        raise TypeError(f"the features extractor {type(extractor).__name__} has forward hooks")
    forward = type(extractor).forward
    flatten = _sb3("stable_baselines3.common.torch_layers", "FlattenExtractor")
    nature = _sb3("stable_baselines3.common.torch_layers", "NatureCNN")
    if flatten is not None and forward is flatten.forward:
        return [], True
    if nature is not None and forward is nature.forward:
        shape = tuple(int(v) for v in qnet.observation_space.shape)
        return [nn.Unflatten(1, shape), *_leaves(extractor.cnn), *_leaves(extractor.linear)], False
    raise TypeError(
        f"unsupported SB3 features extractor {type(extractor).__name__}: its forward is "
        "arbitrary Python; use FlattenExtractor, NatureCNN, or a subclass of either that keeps "
        "its forward (NatureCNN's: self.linear(self.cnn(x)), of Conv2d/ReLU/Flatten/Linear)")


def _check_qnetwork(qnet: Any) -> None:
    qnetwork = _sb3("stable_baselines3.dqn.policies", "QNetwork")
    base = _sb3("stable_baselines3.common.policies", "BaseModel")
    if qnetwork is None or not isinstance(qnet, qnetwork):
        raise TypeError(f"expected an SB3 DQN or its QNetwork, got {type(qnet).__name__}")
    if type(qnet).forward is not qnetwork.forward or (
            type(qnet).extract_features is not base.extract_features):
        raise TypeError(f"{type(qnet).__name__} overrides QNetwork.forward or extract_features: "
                        "the bounds would not be of the function it computes")
    if qnet._forward_hooks or qnet._forward_pre_hooks:
        raise TypeError(f"{type(qnet).__name__} has forward hooks")
    if not isinstance(qnet.q_net, nn.Sequential):
        raise TypeError(f"{type(qnet).__name__}.q_net must be an nn.Sequential")


def sb3_q_network(qnet: Any) -> nn.Sequential:
    """An ``nn.Sequential`` of flat observations (NCHW order) computing ``qnet(obs)``.

    For ``MlpPolicy`` on observations SB3 does not scale it is ``qnet.q_net`` itself; otherwise a
    ``Sequential`` sharing ``qnet``'s layers (not copies), made once per ``qnet`` and remade when
    its extractor, head or observation space is replaced. Raises ``TypeError`` naming what
    cannot be bounded (observation space, extractor, an overridden ``forward``, hooks).

    :param qnet: an SB3 ``QNetwork`` (``model.q_net``).
    """
    key = (id(qnet.features_extractor), id(qnet.q_net), id(qnet.observation_space),
           qnet.normalize_images)
    cached = _COMPOSED.get(qnet)
    if cached is not None and cached[0] == key:
        return cached[1]
    _check_qnetwork(qnet)
    divisor = _divisor(qnet.observation_space, qnet.normalize_images)
    extractor, plain = _extractor_layers(qnet)
    if plain and divisor is None:
        seq = qnet.q_net
    else:
        scale = [] if divisor is None else [ObservationScale(divisor)]
        seq = nn.Sequential(*scale, *extractor, *_leaves(qnet.q_net))
    _COMPOSED[qnet] = (key, seq)
    return seq
