"""One RVO2 step of agent 1 against one neighbour (agent 0), with a collaboration coefficient.

Why: pyrvo (upstream RVO2) has no collaboration coefficient, and the reference environment's
anti-collaborative agent needs one. This is a numpy re-implementation of one
``RVOSimulator::doStep`` of the mit-acl fork of RVO2 (Python-RVO2 @56b2451, ``src/Agent.cpp``,
Apache-2.0) as seen by one agent with one agent neighbour and no obstacles (exact for the
two-agent domain: the reference's neighbour distance is infinite), vectorised over episodes.
RVO2 computes in float32 and stores positions in float32; with the default ``dtype=np.float32``
every operation is done in the order Agent.cpp / Vector2.h do it, so the result is RVO2's bit for
bit (pyrvo and the fork alike, for ``c = 0.5``): +, -, *, / and sqrt are correctly rounded in
IEEE float32 on every CPU, and neither RVO2 build fuses them (no FMA). ``np.float64`` gives the
same algorithm in double precision (no float32 rounding, so not pyrvo's numbers).

Collaboration coefficient ``c`` (``collabCoeff_``, Agent.cpp lines 291-415):

- ``c > 0``: the ORCA half-plane through ``v_self + c * u`` (standard ORCA is ``c = 0.5``);
- ``c == 0``: no agent constraint: the preferred velocity clipped to the max-speed circle;
- ``c < 0``: two half-planes bounded by the velocity obstacle's legs, facing inward, both through
  ``v_other + (p_other - p_self)``; the preferred velocity becomes
  ``v_other + |c| * unit(p_other - p_self)``.

The constraints then go through RVO2's 2-D linear program (``linearProgram1/2/3``), here for any
small number of lines with per-episode masks.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RVO_EPSILON", "adversarial_lines", "orca_line", "orca_step", "solve", "to_dtype"]

RVO_EPSILON = 1e-5
"""RVO2's parallel-lines tolerance (``RVO_EPSILON = 0.00001f``, Definitions.h line 52)."""


def to_dtype(x: np.ndarray | float, dtype: type) -> np.ndarray:
    """``x`` as ``dtype`` (float64 -> float32 rounds to nearest, as RVO2's bindings do).

    :param x: a number or array.
    :param dtype: ``np.float32`` (RVO2's) or ``np.float64``.
    """
    return np.asarray(x, dtype=np.float64).astype(dtype)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # Vector2 operator*(Vector2): x*x' + y*y', each product rounded first (no FMA in RVO2's build)
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _det(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _vec(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([x, y], axis=-1)


def _mul(v: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Vector times scalar, per episode."""
    return v * s[..., None]


def _div(v: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Vector2 ``operator/``: multiplies by ``1 / s`` (not a division per component)."""
    one = np.ones((), dtype=v.dtype)
    return _mul(v, one / s)


def _normalize(v: np.ndarray) -> np.ndarray:
    return _div(v, np.sqrt(_dot(v, v)))


def _where(mask: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-episode select of vectors (mask (n,), a and b (n, 2))."""
    return np.where(mask[..., None], a, b)


def orca_line(
    p_self: np.ndarray,
    v_self: np.ndarray,
    p_other: np.ndarray,
    v_other: np.ndarray,
    combined_radius: np.ndarray,
    c: np.ndarray,
    time_horizon: np.ndarray,
    time_step: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The ORCA half-plane of ``c > 0`` (Agent.cpp lines 299-364): ``(point, direction)``, (n, 2).

    The feasible side is left of ``direction``. RVO2's ``0.5`` is replaced by ``c`` in
    ``point = v_self + c * u`` and nowhere else.

    :param p_self: (n, 2) position of the deciding agent (agent 1).
    :param v_self: (n, 2) its current velocity.
    :param p_other: (n, 2) the neighbour's position (agent 0).
    :param v_other: (n, 2) the neighbour's current velocity.
    :param combined_radius: (n,) sum of both (inflated) radii.
    :param c: (n,) collaboration coefficient (only ``c > 0`` rows are meaningful).
    :param time_horizon: scalar time horizon (s).
    :param time_step: scalar simulator time step (s), used when already overlapping.
    """
    one = np.ones((), dtype=p_self.dtype)
    rel_pos = p_other - p_self
    rel_vel = v_self - v_other
    dist_sq = _dot(rel_pos, rel_pos)
    r = combined_radius
    r_sq = r * r
    inv_th = one / time_horizon
    inv_ts = one / time_step

    # no collision: w runs from the cut-off centre to the relative velocity
    w = rel_vel - inv_th * rel_pos
    w_len_sq = _dot(w, w)
    dot1 = _dot(w, rel_pos)
    on_cutoff = (dot1 < 0) & (dot1 * dot1 > r_sq * w_len_sq)
    w_len = np.sqrt(w_len_sq)
    unit_w = _div(w, w_len)
    cut_dir = _vec(unit_w[..., 1], -unit_w[..., 0])
    cut_u = _mul(unit_w, r * inv_th - w_len)
    leg = np.sqrt(dist_sq - r_sq)
    x, y = rel_pos[..., 0], rel_pos[..., 1]
    left_dir = _div(_vec(x * leg - y * r, x * r + y * leg), dist_sq)
    right_dir = -_div(_vec(x * leg + y * r, -x * r + y * leg), dist_sq)
    leg_dir = _where(_det(rel_pos, w) > 0, left_dir, right_dir)
    leg_u = _mul(leg_dir, _dot(rel_vel, leg_dir)) - rel_vel
    free_dir = _where(on_cutoff, cut_dir, leg_dir)
    free_u = _where(on_cutoff, cut_u, leg_u)

    # already overlapping: project on the cut-off circle of one time step
    wc = rel_vel - inv_ts * rel_pos
    wc_len = np.sqrt(_dot(wc, wc))
    unit_wc = _div(wc, wc_len)
    hit_dir = _vec(unit_wc[..., 1], -unit_wc[..., 0])
    hit_u = _mul(unit_wc, r * inv_ts - wc_len)

    apart = dist_sq > r_sq
    direction = _where(apart, free_dir, hit_dir)
    u = _where(apart, free_u, hit_u)
    return v_self + _mul(u, c), direction


def adversarial_lines(
    p_self: np.ndarray,
    p_other: np.ndarray,
    v_other: np.ndarray,
    combined_radius: np.ndarray,
    c: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``c < 0`` construction (Agent.cpp lines 368-414): ``(points, directions, pref_vel)``.

    Two lines along the velocity obstacle's legs with their feasible sides inward (the left-leg
    direction negated, the right-leg direction not, the opposite of ORCA's choice), both through
    ``v_other + rel_pos``; ``pref_vel = v_other + (-c) * unit(rel_pos)``. When the agents already
    overlap the legs are NaN (``sqrt`` of a negative number): no constraint is then ever violated
    and RVO2 returns the preferred velocity clipped to max speed; so does this.

    :param p_self: (n, 2) position of the deciding agent.
    :param p_other: (n, 2) the neighbour's position.
    :param v_other: (n, 2) the neighbour's velocity.
    :param combined_radius: (n,) sum of both radii.
    :param c: (n,) collaboration coefficient (only ``c < 0`` rows are meaningful).
    :returns: points and directions (n, 2, 2) (left leg first), preferred velocity (n, 2).
    """
    rel_pos = p_other - p_self
    dist_sq = _dot(rel_pos, rel_pos)
    r = combined_radius
    leg = np.sqrt(dist_sq - r * r)
    x, y = rel_pos[..., 0], rel_pos[..., 1]
    left = -_div(_vec(x * leg - y * r, x * r + y * leg), dist_sq)
    right = _div(_vec(x * leg + y * r, -x * r + y * leg), dist_sq)
    apex = v_other + rel_pos
    points = np.stack([apex, apex], axis=1)
    directions = np.stack([left, right], axis=1)
    pref = v_other + _mul(_normalize(rel_pos), -c)
    return points, directions, pref


def _lp1(
    points: np.ndarray,
    dirs: np.ndarray,
    valid: np.ndarray,
    no: int,
    radius: np.ndarray,
    opt: np.ndarray,
    direction_opt: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """linearProgram1 (Agent.cpp 477-548): best point on line ``no`` within the earlier lines."""
    p, d = points[:, no], dirs[:, no]
    dot = _dot(p, d)
    disc = dot * dot + radius * radius - _dot(p, p)
    ok = ~(disc < 0)  # a NaN discriminant goes on, as in C++
    sq = np.sqrt(np.where(ok, disc, 0))
    t_left, t_right = -dot - sq, -dot + sq
    for i in range(no):
        denom = _det(d, dirs[:, i])
        numer = _det(dirs[:, i], p - points[:, i])
        parallel = np.abs(denom) <= RVO_EPSILON
        ok &= ~(valid[:, i] & parallel & (numer < 0))
        bound = valid[:, i] & ~parallel
        t = numer / np.where(parallel, 1, denom)
        right = bound & (denom >= 0)
        t_right = np.where(right & (t < t_right), t, t_right)  # std::min(tRight, t)
        t_left = np.where(bound & ~right & (t_left < t), t, t_left)  # std::max(tLeft, t)
        ok &= ~(bound & (t_left > t_right))
    if direction_opt:
        t = np.where(_dot(opt, d) > 0, t_right, t_left)
    else:
        t = _dot(d, opt - p)
        t = np.where(t < t_left, t_left, np.where(t > t_right, t_right, t))
    return ok, p + _mul(d, t)


def _lp2(
    points: np.ndarray,
    dirs: np.ndarray,
    valid: np.ndarray,
    radius: np.ndarray,
    opt: np.ndarray,
    direction_opt: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """linearProgram2 (Agent.cpp 550-581): ``(failed, fail_line, result)`` per episode.

    Lines are taken in order; at the first line whose 1-D program is infeasible an episode stops
    with the result it had before that line (``failed`` True, ``fail_line`` its index).
    """
    if direction_opt:
        result = _mul(opt, radius)
    else:
        outside = _dot(opt, opt) > radius * radius
        result = _where(outside, _mul(_normalize(opt), radius), opt)
    n, n_lines = valid.shape
    failed = np.zeros(n, dtype=bool)
    fail_line = np.full(n, n_lines)
    for i in range(n_lines):
        violated = valid[:, i] & ~failed & (_det(dirs[:, i], points[:, i] - result) > 0)
        if not violated.any():
            continue
        ok, candidate = _lp1(points, dirs, valid, i, radius, opt, direction_opt)
        result = _where(violated & ok, candidate, result)
        newly = violated & ~ok
        failed |= newly
        fail_line = np.where(newly, i, fail_line)
    return failed, fail_line, result


def _lp3(
    points: np.ndarray,
    dirs: np.ndarray,
    valid: np.ndarray,
    begin: np.ndarray,
    radius: np.ndarray,
    result: np.ndarray,
) -> np.ndarray:
    """linearProgram3 (Agent.cpp 583-630): the velocity that least violates the lines.

    No obstacle lines here (``numObstLines = 0``), so every earlier line j < i is turned into a
    line of points equally far from lines i and j, and linearProgram2 optimises in the direction
    of line i's normal; a failure there (float round-off only) keeps the previous result.
    """
    n, n_lines = valid.shape
    distance = np.zeros(n, dtype=result.dtype)
    half = np.asarray(0.5, dtype=result.dtype)
    for i in range(n_lines):
        p_i, d_i = points[:, i], dirs[:, i]
        act = valid[:, i] & (i >= begin) & (_det(d_i, p_i - result) > distance)
        if not act.any():
            continue
        proj_p, proj_d, proj_valid = [], [], []
        for j in range(i):
            p_j, d_j = points[:, j], dirs[:, j]
            determinant = _det(d_i, d_j)
            parallel = np.abs(determinant) <= RVO_EPSILON
            meet = p_i + _mul(d_i, _det(d_j, p_i - p_j) / np.where(parallel, 1, determinant))
            proj_p.append(_where(parallel, half * (p_i + p_j), meet))
            proj_d.append(_normalize(d_j - d_i))
            proj_valid.append(valid[:, j] & ~(parallel & (_dot(d_i, d_j) > 0)))
        shape = (n, 0, 2)
        pp = np.stack(proj_p, axis=1) if proj_p else np.zeros(shape, dtype=result.dtype)
        pd = np.stack(proj_d, axis=1) if proj_d else np.zeros(shape, dtype=result.dtype)
        pv = np.stack(proj_valid, axis=1) if proj_valid else np.zeros((n, 0), dtype=bool)
        normal = _vec(-d_i[..., 1], d_i[..., 0])
        failed, _, candidate = _lp2(pp, pd, pv, radius, normal, True)
        result = _where(act & ~failed, candidate, result)
        distance = np.where(act, _det(d_i, p_i - result), distance)
    return result


def solve(
    points: np.ndarray,
    dirs: np.ndarray,
    valid: np.ndarray,
    max_speed: np.ndarray,
    pref_vel: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """RVO2's velocity selection (Agent.cpp 417-421): linearProgram2, then 3 if it fails.

    :param points: (n, L, 2) a point on each constraint line.
    :param dirs: (n, L, 2) unit directions; the feasible side is left of each.
    :param valid: (n, L) bool, which lines exist for each episode (taken in index order).
    :param max_speed: (n,) radius of the max-speed circle.
    :param pref_vel: (n, 2) the preferred velocity (the LP's target).
    :returns: ``(new_velocity (n, 2), infeasible (n,))``, infeasible where linearProgram3 ran.
    """
    failed, fail_line, result = _lp2(points, dirs, valid, max_speed, pref_vel, False)
    if failed.any():
        result = _lp3(
            points, dirs, valid, np.where(failed, fail_line, valid.shape[1]), max_speed, result
        )
    return result, failed


def orca_step(
    pos: np.ndarray,
    vel: np.ndarray,
    pref_vel: np.ndarray,
    radius: np.ndarray,
    max_speed: np.ndarray,
    c: np.ndarray | float,
    time_horizon: float,
    time_step: float,
    dtype: type = np.float32,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One RVO2 step of agent 1 with agent 0 as its only neighbour.

    Inputs are float64 as the env holds them; they are rounded to ``dtype`` the way the RVO2
    bindings round Python floats to ``float``. Agent 0 is always a neighbour (neighbour distance
    infinite, as in both pyrvo's use here and the reference's ``SENSING_HORIZON = inf``).

    :param pos: (n, 2, 2) positions of agents 0 and 1.
    :param vel: (n, 2, 2) their current velocities.
    :param pref_vel: (n, 2) agent 1's preferred velocity (replaced where ``c < 0``).
    :param radius: (n, 2) radii as given to RVO2 (already inflated).
    :param max_speed: (n,) agent 1's max speed.
    :param c: collaboration coefficient, scalar or (n,).
    :param time_horizon: ORCA time horizon (s).
    :param time_step: simulator time step (s).
    :param dtype: ``np.float32`` (RVO2's arithmetic, bit for bit) or ``np.float64``.
    :returns: ``(new_position (n, 2), new_velocity (n, 2), infeasible (n,))`` of agent 1, float64;
        the position is ``p + v * dt`` computed and stored in ``dtype`` as RVO2's update does.
    """
    n = pos.shape[0]
    p, v = to_dtype(pos, dtype), to_dtype(vel, dtype)
    pv = to_dtype(pref_vel, dtype)
    r = to_dtype(radius, dtype)
    vmax = to_dtype(max_speed, dtype)
    c = to_dtype(np.broadcast_to(c, (n,)), dtype)
    th, ts = to_dtype(time_horizon, dtype), to_dtype(time_step, dtype)
    combined = r[:, 1] + r[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        o_point, o_dir = orca_line(p[:, 1], v[:, 1], p[:, 0], v[:, 0], combined, c, th, ts)
        a_points, a_dirs, a_pref = adversarial_lines(p[:, 1], p[:, 0], v[:, 0], combined, c)
        adversarial = c < 0
        points = np.where(adversarial[:, None, None], a_points, o_point[:, None])
        dirs = np.where(adversarial[:, None, None], a_dirs, o_dir[:, None])
        valid = np.stack([c != 0, adversarial], axis=1)
        target = _where(adversarial, a_pref, pv)
        new_vel, infeasible = solve(points, dirs, valid, vmax, target)
    new_pos = p[:, 1] + new_vel * ts
    return new_pos.astype(np.float64), new_vel.astype(np.float64), infeasible
