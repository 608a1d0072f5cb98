"""Collision avoidance's baselines and carrl.policy.TransformedDQN: Fig. 1's inflated radius."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from carrl.domains.collision_avoidance import OBS_NAMES, SENSED_POSITION, inflate_radius
from carrl.models import load_model
from carrl.policy import CARRLPolicy, TransformedDQN

torch.set_num_threads(1)
OBS = np.array([[3.0, 0.5, 0.1, 1.0, 2.0, 1.0, 0.2, -0.1, 0.5, 1.0, math.hypot(2, 1) - 1.0],
                [2.0, 0.5, 0.0, 1.0, -1.0, 0.5, 0.0, 0.3, 0.5, 1.0, math.hypot(1, 0.5) - 1.0]])


def test_inflate_radius_grows_the_other_agent_and_shrinks_the_gap() -> None:
    errors = SENSED_POSITION.errors([0.3, 0.4])
    shown = inflate_radius(OBS, errors, math.inf)
    changed = [OBS_NAMES.index(n) for n in ("other_radius", "combined_radius", "dist_to_other")]
    np.testing.assert_array_equal(np.delete(shown, changed, axis=1),
                                  np.delete(OBS, changed, axis=1))
    # hypot(0.3, 0.4) = 0.5 within 1 ulp on any libm, then one correctly rounded float64 add
    # per entry and the difference (each at most half an ulp of 1.74): under 4.4e-16 on any CPU
    np.testing.assert_allclose(shown[:, changed] - OBS[:, changed],
                               [[0.5, 0.5, -0.5]] * 2, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(inflate_radius(OBS, SENSED_POSITION.errors(0.0), math.inf), OBS)
    assert OBS[0, 4] == 2.0  # the input is not changed in place
    with pytest.raises(ValueError, match="L_inf"):
        inflate_radius(OBS, errors, 2.0)
    with pytest.raises(ValueError, match="errors must have shape"):
        inflate_radius(OBS, np.zeros((3, 2)), math.inf)


def test_transformed_dqn_acts_on_what_the_transform_shows() -> None:
    net = load_model("collision-avoidance")
    baseline = TransformedDQN(net, inflate_radius, 0.3, sensor=SENSED_POSITION,
                              name="inflated-radius")
    nominal = CARRLPolicy(net, 0.0, sensor=SENSED_POSITION)
    expect = nominal.predict(inflate_radius(OBS, SENSED_POSITION.errors(0.3), math.inf))[0]
    np.testing.assert_array_equal(baseline.predict(OBS)[0], expect)
    at_zero = TransformedDQN(net, inflate_radius, 0.0, sensor=SENSED_POSITION)
    np.testing.assert_array_equal(at_zero.predict(OBS)[0], nominal.predict(OBS)[0])
    assert "inflated-radius" in repr(baseline)
    with pytest.raises(TypeError, match="callable"):
        TransformedDQN(net, "inflate", 0.3, sensor=SENSED_POSITION)
    broken = TransformedDQN(net, lambda obs, errors, p: obs[:, :5], 0.3, sensor=SENSED_POSITION)
    with pytest.raises(ValueError, match="returned shape"):
        broken.predict(OBS)
