"""Campus revisits under chosen conditions: route=, reverse=, lane_m= and drive= (odometry.sim.scenarios)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from loopclosure.errors import ConfigError
from odometry.datasets import open_sequence

BASE = "sim:campus?seed=4&sessions=2&length_m=240&sensor=vlp16&agents=1"


def _planar(seq):
    poses = seq.gt_poses
    return poses[:, :2, 3], np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def _against(reference, other):
    """For every frame of ``other``: signed lateral offset (left +) from the nearest frame of ``reference``,
    and the heading difference in degrees."""
    ref_xy, ref_yaw = _planar(reference)
    xy, yaw = _planar(other)
    _, nearest = cKDTree(ref_xy).query(xy)
    left = np.column_stack([-np.sin(ref_yaw[nearest]), np.cos(ref_yaw[nearest])])
    lateral = np.einsum("ij,ij->i", xy - ref_xy[nearest], left)
    turn = np.degrees(np.abs((yaw - ref_yaw[nearest] + np.pi) % (2 * np.pi) - np.pi))
    return lateral, turn


@pytest.fixture(scope="module")
def forward():
    return open_sequence(f"{BASE}&session=0")


def test_plain_options_leave_a_session_as_it_was(forward):
    explicit = open_sequence(f"{BASE}&session=0&route=0&drive=0&reverse=0&lane_m=0")
    np.testing.assert_array_equal(explicit.gt_poses, forward.gt_poses)
    np.testing.assert_array_equal(explicit.positions, forward.positions)
    assert explicit.name == forward.name
    np.testing.assert_array_equal(explicit.plan.agents.start, forward.plan.agents.start)


def test_route_drives_another_sessions_route_in_this_sessions_season(forward):
    winter = open_sequence(f"{BASE}&session=1&route=0")
    np.testing.assert_array_equal(winter.gt_poses, forward.gt_poses)
    assert winter.plan.world_key != forward.plan.world_key  # another season and other parked cars
    assert winter.plan.world_key[:4] == forward.plan.world_key[:4]  # in the same town
    own = open_sequence(f"{BASE}&session=1")
    assert len(own) != len(forward) or not np.allclose(own.gt_poses, forward.gt_poses)


def test_reverse_drives_the_same_streets_back_in_the_other_lane(forward):
    back = open_sequence(f"{BASE}&session=0&reverse=1")
    xy, _ = _planar(forward)
    back_xy, _ = _planar(back)
    assert np.linalg.norm(back_xy[0] - xy[-1]) < 5.0 and np.linalg.norm(back_xy[-1] - xy[0]) < 5.0
    # Each corner is 7 m shorter or longer in the other lane (two lane offsets on both legs).
    assert back.path_length() == pytest.approx(forward.path_length(), rel=0.1)
    lateral, turn = _against(forward, back)
    straight = turn > 170  # away from the corners
    assert straight.mean() > 0.7
    # Right-hand traffic: the other lane lies to the forward drive's left, two lane offsets over.
    assert np.median(lateral[straight]) == pytest.approx(3.5, abs=0.3)


def test_lane_shift_drives_the_same_direction_one_lane_over(forward):
    shifted = open_sequence(f"{BASE}&session=0&lane_m=3.5")
    lateral, turn = _against(forward, shifted)
    straight = turn < 10
    assert straight.mean() > 0.7
    assert np.median(lateral[straight]) == pytest.approx(3.5, abs=0.3)


def test_another_drive_has_its_own_driver_traffic_and_noise(forward):
    again = open_sequence(f"{BASE}&session=0&drive=1")
    lateral, turn = _against(forward, again)
    assert np.median(np.abs(lateral)) < 0.5 and np.median(turn) < 5  # the same lane of the same streets
    n = min(len(again), len(forward))
    gaps = np.linalg.norm(again.gt_poses[:n, :2, 3] - forward.gt_poses[:n, :2, 3], axis=1)
    assert gaps.max() > 0.5  # other cruise speeds and lane wander: the frames fall elsewhere
    assert np.std(lateral) > 0.05
    assert again.plan.world_key == forward.plan.world_key  # same season and parked cars
    assert not np.array_equal(again.plan.agents.start, forward.plan.agents.start)  # other traffic
    assert again.name != forward.name and "drive1" in again.name
    other_noise = np.random.default_rng([4, 0, 5, 17, 1]).random(3)
    np.testing.assert_array_equal(again.plan.rng(5, 17).random(3), other_noise)
    np.testing.assert_array_equal(forward.plan.rng(5, 17).random(3), np.random.default_rng([4, 0, 5, 17]).random(3))


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ("session=0&route=2", "route must lie in"),
        ("session=0&drive=-1", "drive must be >= 0"),
        ("session=0&lane_m=5", "leaves the driving lanes"),
        ("session=0&lane_m=-1", "leaves the driving lanes"),
        ("session=0&reverse=maybe", "must be 0 or 1"),
        ("session=0&lane_m=left", "must be a number"),
    ],
)
def test_bad_revisit_options_get_clear_errors(options, match):
    with pytest.raises(ConfigError, match=match):
        open_sequence(f"{BASE}&{options}")


def test_town_does_not_take_the_campus_revisit_options():
    with pytest.raises(ConfigError, match="does not take option"):
        open_sequence("sim:town?seed=3&length_m=60&reverse=1")
