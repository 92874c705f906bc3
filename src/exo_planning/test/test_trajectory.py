"""Quintic Hermite / minimum-jerk trajectories: boundary conditions, continuity, peak speed."""

import numpy as np
import pytest

from exo_planning.trajectory import JointTrajectorySpline, TrajectoryError, hold, min_jerk_peak_speed, min_jerk_segment


def random_spline(seed=0, n=6, joints=3, start=2.0):
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.5, 2.0, n)) - 0.3
    p, v, a = rng.normal(size=(n, joints)), rng.normal(size=(n, joints)), rng.normal(size=(n, joints))
    return JointTrajectorySpline(times, p, v, a, start_time_s=start), times + start, p, v, a


def test_waypoint_conditions_hold_exactly():
    spline, t, p, v, a = random_spline()
    q, dq, ddq = spline.sample(t)
    np.testing.assert_allclose(q, p, atol=1e-10)
    np.testing.assert_allclose(dq, v, atol=1e-9)
    np.testing.assert_allclose(ddq, a, atol=1e-8)


def test_interval_equals_independent_quintic_solve():
    spline, t, p, v, a = random_spline(seed=4)
    i = 2
    T = t[i + 1] - t[i]

    def rows(tau):
        """q, dq, ddq rows of the monomial basis 1, tau, ..., tau^5."""
        return np.array(
            [
                [1, tau, tau**2, tau**3, tau**4, tau**5],
                [0, 1, 2 * tau, 3 * tau**2, 4 * tau**3, 5 * tau**4],
                [0, 0, 2, 6 * tau, 12 * tau**2, 20 * tau**3],
            ]
        )

    system = np.vstack([rows(0.0), rows(T)])
    rhs = np.vstack([p[i], v[i], a[i], p[i + 1], v[i + 1], a[i + 1]])
    coef = np.linalg.solve(system, rhs)  # (6, joints)
    taus = np.linspace(0.0, T, 9)
    q, dq, ddq = spline.sample(t[i] + taus)
    for k, tau in enumerate(taus):
        expected = rows(tau) @ coef
        np.testing.assert_allclose([q[k], dq[k], ddq[k]], expected, atol=1e-9)


def test_position_velocity_acceleration_continuous_across_waypoints():
    spline, t, *_ = random_spline(seed=1)
    eps = 1e-7
    for ti in t[1:-1]:
        left = np.array(spline.sample(ti - eps))
        right = np.array(spline.sample(ti + eps))
        np.testing.assert_allclose(left, right, atol=1e-4)  # jerk * eps ~ 1e-6; a jump would be O(1)


def test_missing_velocities_give_minimum_jerk_rest_to_rest():
    q0, q1 = np.array([0.1, -1.2, 1.4]), np.array([0.6, -0.4, 2.2])
    seg = min_jerk_segment(q0, q1, start_time_s=8.0, duration_s=5.0)
    s = np.linspace(0, 1, 23)
    q, dq, ddq = seg.sample(8.0 + 5.0 * s)
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    np.testing.assert_allclose(q, q0 + np.outer(shape, q1 - q0), atol=1e-12)
    np.testing.assert_allclose(dq[[0, -1]], 0.0, atol=1e-12)
    np.testing.assert_allclose(ddq[[0, -1]], 0.0, atol=1e-12)
    assert seg.end_time == 13.0 and seg.duration == 5.0 and seg.start_time == 8.0


def test_min_jerk_peak_velocity_is_1_875_dq_over_t():
    q0, q1, T = np.array([0.0, 1.0]), np.array([0.8, -0.5]), 4.0
    seg = min_jerk_segment(q0, q1, 0.0, T)
    _, dq, _ = seg.sample(np.linspace(0, T, 4001))
    np.testing.assert_allclose(np.abs(dq).max(axis=0), 1.875 * np.abs(q1 - q0) / T, rtol=1e-9)
    np.testing.assert_allclose(np.abs(seg.sample(T / 2)[1]), 1.875 * np.abs(q1 - q0) / T, rtol=1e-12)
    np.testing.assert_allclose(min_jerk_peak_speed(q0, q1, T), [0.375, 0.703125])


def test_holds_first_and_last_point_outside_the_interval():
    spline, t, p, *_ = random_spline(seed=2)
    q, dq, ddq = spline.sample(np.array([t[0] - 5.0, t[-1] + 7.0]))
    np.testing.assert_array_equal(q, [p[0], p[-1]])
    np.testing.assert_array_equal(dq, 0.0)
    np.testing.assert_array_equal(ddq, 0.0)


def test_vectorised_sampling_equals_scalar_sampling():
    spline, t, *_ = random_spline(seed=3)
    times = np.linspace(t[0] - 1, t[-1] + 1, 57)
    q, dq, ddq = spline.sample(times)
    for k, tk in enumerate(times):
        qs, dqs, ddqs = spline.sample(float(tk))
        assert qs.shape == (3,)
        np.testing.assert_allclose([qs, dqs, ddqs], [q[k], dq[k], ddq[k]], atol=1e-13)
    grid = spline.sample(times[:20].reshape(4, 5))[0]
    assert grid.shape == (4, 5, 3)
    np.testing.assert_array_equal(grid.reshape(20, 3), q[:20])


def test_hold_and_single_point_are_constant():
    h = hold([0.1, 0.2], 3.0, 2.0)
    q, dq, _ = h.sample(np.linspace(0, 6, 13))
    np.testing.assert_array_equal(q, np.tile([0.1, 0.2], (13, 1)))
    np.testing.assert_array_equal(dq, 0.0)
    single = JointTrajectorySpline([1.0], [[0.5, -0.5]])
    assert single.duration == 0.0
    np.testing.assert_array_equal(single.sample([0.0, 1.0, 9.0])[0], [[0.5, -0.5]] * 3)


def test_shifted_and_points():
    spline, t, p, v, a = random_spline(seed=5, start=0.0)
    later = spline.shifted(10.0)
    np.testing.assert_allclose(later.sample(t + 10.0)[0], p, atol=1e-10)
    pts = spline.points()
    assert [x[0] for x in pts] == pytest.approx(t)
    np.testing.assert_array_equal(pts[2][2], v[2])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"times_s": [0.0, 1.0, 1.0], "positions": [[0.0]] * 3}, "strictly increasing"),
        ({"times_s": [0.0, 2.0, 1.0], "positions": [[0.0]] * 3}, "strictly increasing"),
        ({"times_s": [0.0, 1.0], "positions": [[0.0], [np.nan]]}, "finite"),
        ({"times_s": [0.0, np.inf], "positions": [[0.0], [1.0]]}, "finite"),
        ({"times_s": [0.0, 1.0], "positions": [[0.0, 1.0]]}, "shape"),
        ({"times_s": [0.0, 1.0], "positions": [0.0, 1.0]}, "shape"),
        ({"times_s": [0.0, 1.0], "positions": [[0.0], [1.0]], "velocities": [[0.0, 0.0]]}, "shape"),
        ({"times_s": [], "positions": []}, "non-empty"),
    ],
)
def test_malformed_trajectories_are_rejected(kwargs, match):
    with pytest.raises(TrajectoryError, match=match):
        JointTrajectorySpline(**kwargs)


def test_bad_sample_time_and_duration_rejected():
    seg = min_jerk_segment([0.0], [1.0], 0.0, 1.0)
    with pytest.raises(TrajectoryError, match="finite"):
        seg.sample(np.nan)
    with pytest.raises(TrajectoryError, match="positive"):
        min_jerk_segment([0.0], [1.0], 0.0, 0.0)
    with pytest.raises(TrajectoryError, match="equal length"):
        min_jerk_segment([0.0, 1.0], [1.0], 0.0, 1.0)
