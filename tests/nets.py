"""Small seeded torch networks shared by the attack and defense tests."""

import torch
from torch import nn


def random_net(seed: int, n: int = 6, hidden: int = 16, actions: int = 5) -> nn.Sequential:
    """An ``n``-``hidden``-``hidden``-``actions`` ReLU MLP with seeded default initialisation."""
    torch.manual_seed(seed)
    return nn.Sequential(
        nn.Linear(n, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
        nn.Linear(hidden, actions),
    )
