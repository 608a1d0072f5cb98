"""carrl.threats.sensor: one reading of eps (errors), the radius, and the ball a sensor returns."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carrl.certify import Ball
from carrl.domains.collision_avoidance import PAPER_LITERAL, SENSED_POSITION, SENSORS
from carrl.threats.sensor import DirectSensor

SENSOR = DirectSensor("test", 5, (1, 3), scale=(1.0, 2.0))


def test_errors_reads_each_shape_one_way() -> None:
    assert SENSOR.errors(0.5).tolist() == [[0.5, 0.5]]
    assert SENSOR.errors([0.1, 0.2]).tolist() == [[0.1, 0.2]]  # a 1-D eps is per component
    assert SENSOR.errors([[0.1], [0.3]], rows=2).tolist() == [[0.1, 0.1], [0.3, 0.3]]
    assert SENSOR.errors([[0.1, 0.2], [0.3, 0.4]], rows=2).shape == (2, 2)
    with pytest.raises(ValueError, match=r"\(2,\), \(3, 2\) or \(3, 1\)"):
        SENSOR.errors([0.1, 0.2, 0.3], rows=3)  # one value per row must be a column
    with pytest.raises(ValueError, match="finite and >= 0"):
        SENSOR.errors(-0.1)
    with pytest.raises(TypeError, match="number or an array"):
        SENSOR.errors("0.1")


def test_the_radius_scales_the_moved_entries_and_the_ball_is_built_once() -> None:
    obs = np.zeros((2, 5))
    radius = SENSOR.radius(obs, [0.1, 0.2], math.inf)
    assert radius.tolist() == [[0, 0.1, 0, 0.4, 0]] * 2
    ball = SENSOR.ball(obs, SENSOR.errors([0.1, 0.2]), math.inf)
    np.testing.assert_array_equal(ball.eps, radius)
    assert ball.batch == 2


@pytest.mark.parametrize("p, factor", [(math.inf, 1.0), (2.0, math.sqrt(2)), (1.0, 2.0)])
def test_the_sensed_position_covers_the_gap(p: float, factor: float) -> None:
    obs = np.zeros((1, 11))
    obs[0, 4:6] = [2.0, 1.0]
    radius = SENSED_POSITION.radius(obs, 0.1, p)[0]
    np.testing.assert_allclose(radius[[4, 5]], 0.1 * factor)
    gap = math.hypot(0.1, 0.1) if p == math.inf else factor * 0.1
    assert radius[10] == pytest.approx(gap)
    assert np.count_nonzero(radius) == 3


def test_the_paper_literal_ball_leaves_the_gap_out_and_misses_the_true_state() -> None:
    true = np.zeros((1, 11))
    true[0, 4:6], true[0, 10] = [2.0, 1.0], math.hypot(2.0, 1.0) - 1.0
    delta = np.array([[0.1, -0.1]])
    sensed = SENSED_POSITION.observe_np(true, delta)
    np.testing.assert_array_equal(PAPER_LITERAL.observe_np(true, delta), sensed)
    ours, literal = (s.radius(sensed, 0.1, math.inf) for s in (SENSED_POSITION, PAPER_LITERAL))
    np.testing.assert_array_equal(literal[:, 4:6], ours[:, 4:6])
    assert literal[0, 10] == 0 and ours[0, 10] > 0
    assert Ball(sensed, ours, math.inf).contains(true).all()
    assert not Ball(sensed, literal, math.inf).contains(true).any()  # the gap moved, unseen
    assert list(SENSORS)[:2] == ["sensed-position", "paper-literal"]  # the default first
