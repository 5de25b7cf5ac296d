"""Bearing and distance of the target from its box (carpe.geometry), on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carpe.config import CameraConfig
from carpe.geometry import target_pose
from carpe.types import TargetPose

CAMERA = CameraConfig(fx=500.0, fy=500.0, cx=320.0, cy=240.0, height_m=1.0, pitch_rad=0.0)
SIZE = (2000, 1000)  # (width, height): large enough that the boxes below do not touch the bottom


def test_not_configured_gives_none():
    assert target_pose((0, 0, 10, 10), CameraConfig(), (640, 480)) is None


def test_bad_intrinsics_raise():
    with pytest.raises(ValueError, match="fx and fy must be positive"):
        target_pose((0, 0, 10, 10), CameraConfig(fx=500.0, fy=0.0), (640, 480))


def test_bearing():
    # Box centre u = (800 + 840) / 2 = 820: atan((820 - 320) / 500) = atan(1) = pi / 4, to the right.
    assert target_pose((800, 100, 840, 300), CAMERA, SIZE).bearing_rad == pytest.approx(math.pi / 4)
    # Centre u = -180: atan(-500 / 500) = -pi / 4, to the left.
    assert target_pose((-200, 100, -160, 300), CAMERA, SIZE).bearing_rad == pytest.approx(-math.pi / 4)
    # On the optical axis.
    assert target_pose((300, 100, 340, 300), CAMERA, SIZE).bearing_rad == 0.0


def test_ground_plane_distance():
    # Camera 1 m high, pitch 0: feet at v = 740, atan((740 - 240) / 500) = pi / 4 below the horizon,
    # distance = 1 / tan(pi / 4) = 1 m.
    pose = target_pose((300, 500, 340, 740), CAMERA, SIZE)
    assert pose == TargetPose(0.0, pytest.approx(1.0), "ground_plane")
    # v = 490: atan(250 / 500) = atan(0.5), distance = 1 / 0.5 = 2 m.
    assert target_pose((300, 300, 340, 490), CAMERA, SIZE).distance_m == pytest.approx(2.0)
    # Height scales the distance: 1.5 m high, same ray -> 3 m.
    high = CameraConfig(fx=500.0, fy=500.0, cx=320.0, cy=240.0, height_m=1.5)
    assert target_pose((300, 300, 340, 490), high, SIZE).distance_m == pytest.approx(3.0)


def test_pitch_adds_to_the_ray_angle():
    # Feet on the principal row (v = cy): the ray is the optical axis, pitched down 30 degrees:
    # distance = 1 / tan(30 deg) = sqrt(3).
    pitched = CameraConfig(fx=500.0, fy=500.0, cx=320.0, cy=240.0, height_m=1.0, pitch_rad=math.radians(30))
    assert target_pose((300, 100, 340, 240), pitched, SIZE).distance_m == pytest.approx(math.sqrt(3))


def test_at_or_above_horizon_has_no_distance():
    # v = cy with pitch 0: the ray is horizontal and never meets the floor; v < cy points upwards.
    for y2 in (240, 100):
        pose = target_pose((300, 0, 340, y2), CAMERA, SIZE)
        assert pose.distance_m is None and pose.method == "none"


def test_box_touching_bottom_edge_has_no_distance():
    # Image 640 x 480: a box reaching y2 >= 479 has its feet cut off by the image border, so y2 is
    # not where the person stands; the bearing is still known.
    for y2 in (480, 479.5, 479):
        pose = target_pose((300, 100, 340, y2), CAMERA, (640, 480))
        assert pose == TargetPose(0.0, None, "none")
    # 1.5 px above the edge is not cut off: atan((478.5 - 240) / 500) -> 500 / 238.5 m.
    assert target_pose((300, 100, 340, 478.5), CAMERA, (640, 480)).distance_m == pytest.approx(500 / 238.5)


def test_depth_median_of_box_centre():
    depth = np.full((480, 640), 9.0, dtype=np.float32)  # background far away
    # Box x 100..200, y 100..300: its central half is x 125..175, y 150..250.
    depth[150:250, 125:175] = 2.0
    depth[150:160, 125:175] = 0.0  # invalid (no return): ignored
    depth[160:170, 125:175] = np.nan  # invalid: ignored
    depth[170:175, 125:175] = 2.5  # a few larger values: the median stays 2.0
    pose = target_pose((100, 100, 200, 300), CAMERA, (640, 480), depth=depth)
    assert pose == TargetPose(pytest.approx(math.atan((150 - 320) / 500)), 2.0, "depth")


def test_depth_works_when_feet_are_cut_off():
    depth = np.full((480, 640), 1.25, dtype=np.float32)
    pose = target_pose((300, 200, 340, 480), CAMERA, (640, 480), depth=depth)
    assert pose == TargetPose(0.0, 1.25, "depth")


def test_depth_without_valid_values_falls_back_to_ground_plane():
    depth = np.zeros((1000, 2000), dtype=np.float32)
    pose = target_pose((300, 500, 340, 740), CAMERA, SIZE, depth=depth)
    assert pose == TargetPose(0.0, pytest.approx(1.0), "ground_plane")


def test_depth_shape_must_match_image_size():
    with pytest.raises(ValueError, match="H x W"):
        target_pose((0, 0, 10, 10), CAMERA, (640, 480), depth=np.ones((640, 480), dtype=np.float32))
