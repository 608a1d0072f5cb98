"""The MinAtar paper's DQN (Young & Tian 2019, its ``examples/dqn.py``) in SB3.

Network: ``Conv2d(C, 16, 3, stride=1)`` (no padding: 10x10 -> 8x8), ReLU, ``Linear(1024, 128)``,
ReLU, ``Linear(128, n_actions)``. In SB3 that is the features extractor ``MinAtarCNN`` (a
``NatureCNN`` subclass keeping NatureCNN's ``cnn``/``linear`` attributes and its inherited
``forward``, so ``carrl.certify.sb3`` lowers it exactly as it lowers ``CnnPolicy``'s NatureCNN)
and ``net_arch=[]``, so the Q head is one Linear (SB3 gives a custom extractor ``[64, 64]``
otherwise).

Hyperparameters from the paper's code (the constants of ``examples/dqn.py``): replay 100,000,
batch 32, one update per frame, target copied every 1,000 frames, replay start 5,000 frames of
uniform random actions, epsilon 1 -> 0.1 linearly over the 100,000 frames after replay start
(``PaperEpsilon``), gamma 0.99, Huber loss (SB3's), centered RMSProp with lr 2.5e-4,
squared-gradient decay 0.95, eps 0.01 and no momentum (the script defines a momentum constant
but never passes it), no gradient clipping (SB3 clips to norm 10 by default: set to infinity
here). What SB3 does differently: it copies the target net every 1,000 env steps (the script:
every 1,000 updates, which start at frame 5,000: the same frames up to one) and sets epsilon
after each step (one frame late).

SB3 archives pickle these classes by their module path: they must stay importable as
``carrl.domains.minatar.agent.MinAtarCNN`` and ``.PaperEpsilon`` for the shipped model to load.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, NatureCNN
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

__all__ = ["ANNEAL_FRAMES", "FINAL_EPS", "PAPER_BREAKOUT_CURVE", "PAPER_DQN", "RANDOM_SCORE",
           "MinAtarCNN", "PaperEpsilon", "make_minatar_dqn"]

PAPER_DQN: dict[str, Any] = {
    "buffer_size": 100_000,
    "batch_size": 32,
    "learning_rate": 2.5e-4,
    "learning_starts": 5_000,
    "train_freq": 1,
    "gradient_steps": 1,
    "target_update_interval": 1_000,
    "gamma": 0.99,
}
"""The paper script's DQN keywords (``TrainConfig.dqn``); clipping, the optimizer, the network and
epsilon are set by ``make_minatar_dqn``."""
ANNEAL_FRAMES = 100_000
FINAL_EPS = 0.1
PAPER_BREAKOUT_CURVE = {50_000: 1.3, 75_000: 3.9, 100_000: 4.5, 125_000: 4.9, 150_000: 5.4,
                        175_000: 5.7, 200_000: 6.1, 225_000: 6.4, 250_000: 6.8}
"""The MinAtar paper's Breakout DQN learning curve (mean return of the last 100 training
episodes, epsilon-greedy, 30 runs; DQN with experience replay) at our frame counts, read off the
learning-curve figure its repository's README publishes (``img/learning_curves.gif``) from the
axis ticks (~23 pixels per return unit): +-0.2 in return, worse below 75k frames where the
curves overlap."""
RANDOM_SCORE = 0.5
"""Breakout's return under uniformly random play (MinAtar's README; our first 10,000 frames,
all random: 0.48)."""


class MinAtarCNN(NatureCNN):
    """``relu(Linear(flatten(relu(conv3x3_16(x)))))``: the paper's network up to the Q head.

    ``NatureCNN.__init__`` is skipped on purpose (it insists on a uint8 image space and builds the
    Atari layers); ``forward`` is NatureCNN's own, ``self.linear(self.cnn(x))``.

    :param observation_space: a ``(C, H, W)`` Box (``MinAtarEnv``'s).
    :param features_dim: hidden units of the fully connected layer (paper: 128).
    :param channels: conv output channels (paper: 16).
    """

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 128,
                 channels: int = 16) -> None:
        BaseFeaturesExtractor.__init__(self, observation_space, features_dim)
        c, h, w = observation_space.shape
        self.cnn = nn.Sequential(nn.Conv2d(c, channels, kernel_size=3, stride=1), nn.ReLU(),
                                 nn.Flatten())
        self.linear = nn.Sequential(nn.Linear(channels * (h - 2) * (w - 2), features_dim),
                                    nn.ReLU())


class PaperEpsilon:
    """Epsilon as in the paper: 1 until replay start, then linear to 0.1 over 100k frames.

    SB3 calls the schedule with ``progress_remaining = 1 - t / total``; ``t`` is recovered from it.

    :param total_frames: the ``total_timesteps`` handed to ``learn``.
    :param start: replay start (frames of uniform random play).
    """

    def __init__(self, total_frames: int, start: int = PAPER_DQN["learning_starts"]) -> None:
        self.total_frames = total_frames
        self.start = start

    def __call__(self, progress_remaining: float) -> float:
        t = (1.0 - progress_remaining) * self.total_frames
        done = min(max(t - self.start, 0.0) / ANNEAL_FRAMES, 1.0)
        return 1.0 + (FINAL_EPS - 1.0) * done


def make_minatar_dqn(env: VecEnv, dqn: Mapping[str, Any], seed: int, total_frames: int) -> DQN:
    """An untrained SB3 ``DQN`` with the paper's network, optimizer and epsilon schedule.

    The ``Domain.make_dqn`` of the MinAtar domain (``carrl.training.train.build_model``).

    :param env: the training environment.
    :param dqn: the config's DQN keywords (``PAPER_DQN``; ``policy_kwargs`` is replaced).
    :param seed: seed for SB3 (initial weights, replay sampling, exploration).
    :param total_frames: the frame budget (it sets the epsilon schedule).
    """
    kwargs = {k: v for k, v in dqn.items() if k != "policy_kwargs"}
    policy_kwargs = {"features_extractor_class": MinAtarCNN,
                     "features_extractor_kwargs": {"features_dim": 128}, "net_arch": [],
                     "optimizer_class": torch.optim.RMSprop,
                     "optimizer_kwargs": {"alpha": 0.95, "eps": 0.01, "centered": True,
                                          "foreach": True}}
    model = DQN("CnnPolicy", env, policy_kwargs=policy_kwargs, seed=seed, verbose=0,
                device="cpu", max_grad_norm=math.inf, **kwargs)
    model.exploration_schedule = PaperEpsilon(total_frames, model.learning_starts)
    return model
