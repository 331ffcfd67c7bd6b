import numpy as np
import pytest

from dnfomp_nlp.trajectory import Trajectory
from formulations.se2 import wrap_angle


def _line(n=11):
    x = np.linspace(0.0, 10.0, n)
    return Trajectory(x, np.zeros(n), np.zeros(n), x / 2.0)


def test_validation():
    with pytest.raises(ValueError, match="at least 2"):
        Trajectory([0.0], [0.0], [0.0], [0.0])
    with pytest.raises(ValueError, match="same length"):
        Trajectory([0, 1], [0, 1], [0], [0, 1])
    with pytest.raises(ValueError, match="strictly increasing"):
        Trajectory([0, 1], [0, 1], [0, 0], [1, 1])
    with pytest.raises(ValueError, match="non-finite"):
        Trajectory([0, np.nan], [0, 1], [0, 0], [0, 1])
    with pytest.raises(ValueError, match="shape"):
        Trajectory.from_poses(np.zeros((3, 3)))


def test_dict_round_trip_and_poses():
    tr = Trajectory([0, 1.5, 3], [0, 0.5, -1], [0.1, 3.1, -3.1], [0, 0.7, 2])
    back = Trajectory.from_dict(tr.to_dict())
    assert np.array_equal(back.poses, tr.poses)
    assert set(tr.to_dict()) == {"x", "y", "theta", "t"}
    assert tr.poses.shape == (3, 4) and tr.n == 3
    assert np.array_equal(Trajectory.from_poses(tr.poses).poses, tr.poses)
    with pytest.raises(ValueError, match="unknown"):
        Trajectory.from_dict({**tr.to_dict(), "v": [1, 2, 3]})


def test_at_interpolates_and_wraps_heading():
    tr = Trajectory([0, 2], [0, 4], [3.0, -3.0], [0, 2])  # heading crosses +-pi
    p = tr.at(np.array([-1.0, 1.0, 5.0]))
    assert np.allclose(p[1, :2], [1.0, 2.0])
    # short way from 3.0 to -3.0 goes through pi
    assert abs(abs(p[1, 2]) - np.pi) < 1e-9
    assert np.allclose(p[0, :3], [0, 0, 3.0]) and np.allclose(p[2, :3], [2, 4, -3.0])
    assert np.allclose(p[:, 3], [-1.0, 1.0, 5.0])


def test_respacing_and_densify():
    tr = Trajectory([0, 1, 10], [0, 0, 0], [0, 0, 0], [0, 5, 6])
    rt = tr.respaced_time(7)
    assert np.allclose(np.diff(rt.t), 1.0)
    ra = tr.respaced_arclength(11)
    assert np.allclose(ra.x, np.linspace(0, 10, 11))
    assert np.isclose(ra.t[-1], 6.0) and np.isclose(ra.t[1], 5.0) and np.isclose(ra.t[2], 5.0 + 1 / 9)
    dn = tr.densified(max_ds=0.25, max_dt=0.05)
    assert np.all(np.hypot(np.diff(dn.x), np.diff(dn.y)) <= 0.25 + 1e-12)
    assert np.all(np.diff(dn.t) <= 0.05 + 1e-12)
    # original poses are kept
    assert np.all(np.isin(tr.t, dn.t))


def test_speed_timing_length():
    tr = _line().with_times_at_speed(5.0)
    assert np.isclose(tr.length, 10.0) and np.isclose(tr.duration, 2.0)
    assert np.allclose(tr.speeds, 5.0)
    with pytest.raises(ValueError):
        _line().with_times_at_speed(0.0)


def test_wrap_angle():
    assert np.allclose(wrap_angle(np.array([0.0, 2 * np.pi + 0.1, -np.pi - 0.1])), [0.0, 0.1, np.pi - 0.1])
