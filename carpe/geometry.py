"""Where the target stands relative to the camera: bearing and distance from its box.

The projective transformation of the second paper (Kuroiwa et al.): a pinhole camera at height h
above a flat floor, tilted down by `pitch`. The ray through image row v points
atan((v - cy) / fy) + pitch below the horizontal; where the ray through the feet (the box's bottom
edge) meets the floor gives the distance along the ground, h / tan(angle). This is the forward
distance (along the ground projection of the optical axis), not the slant range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from carpe.config import CameraConfig
from carpe.errors import UsageError
from carpe.types import TargetPose

# A box whose bottom edge is this close to the image's bottom edge is taken to be cut off there.
BORDER_PX = 1.0


def ground_distance(v: float, camera: CameraConfig) -> float | None:
    """Distance along the floor to the point seen at image row `v`; None if that ray never hits the floor."""
    angle = math.atan((v - camera.cy) / camera.fy) + camera.pitch_rad
    if angle <= 0:
        # At or above the horizon: the ray never meets the floor in front of the camera.
        return None
    return camera.height_m / math.tan(angle)


def depth_distance(box: Sequence[float], depth: np.ndarray) -> float | None:
    """Median of the valid (finite, > 0) depth values in the central half (in each direction) of the box.

    The centre is used because the box's border holds background and the floor, whose depth is not
    the person's; the median ignores the holes and speckle that depth cameras leave on clothing.
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    w, h = x2 - x1, y2 - y1
    rows, cols = depth.shape
    c0 = max(0, math.floor(x1 + 0.25 * w))
    c1 = min(cols, max(c0 + 1, math.ceil(x2 - 0.25 * w)))
    r0 = max(0, math.floor(y1 + 0.25 * h))
    r1 = min(rows, max(r0 + 1, math.ceil(y2 - 0.25 * h)))
    patch = np.asarray(depth[r0:r1, c0:c1], dtype=np.float64)
    valid = patch[np.isfinite(patch) & (patch > 0)]
    return float(np.median(valid)) if valid.size else None


def target_pose(
    box: Sequence[float],
    camera: CameraConfig,
    image_size: tuple[int, int],
    depth: np.ndarray | None = None,
) -> TargetPose | None:
    """Bearing and distance of the person in `box` (x1 y1 x2 y2, pixels).

    `image_size` is (width, height), like cv2's size. Returns None when the camera is not
    configured (fx == 0). With `depth` (H x W, metres) the distance is the depth median of the box
    centre (method "depth"), falling back to the ground plane when the centre has no valid depth.
    The ground plane gives None when the box bottom touches the image bottom (within BORDER_PX):
    then the feet are cut off, y2 is the image edge and not where the person stands, and h / tan(angle)
    would overestimate the distance (the feet lie lower in the image than y2). It also gives None
    when the bottom edge is at or above the horizon.
    """
    if camera.fx == 0:
        return None
    if camera.fx < 0 or camera.fy <= 0:
        raise UsageError(f"camera: fx and fy must be positive (fx = 0 means not configured), got {camera}")
    width, height = image_size
    x1, _, x2, y2 = (float(v) for v in box)
    # Positive to the right: image u grows to the right of the principal point.
    bearing = math.atan(((x1 + x2) / 2.0 - camera.cx) / camera.fx)

    if depth is not None:
        if depth.shape != (height, width):
            raise ValueError(f"depth: expected shape {(height, width)} (H x W), got {depth.shape}")
        distance = depth_distance(box, depth)
        if distance is not None:
            return TargetPose(bearing, distance, "depth")

    if y2 >= height - BORDER_PX:
        return TargetPose(bearing, None, "none")
    distance = ground_distance(y2, camera)
    return TargetPose(bearing, distance, "ground_plane" if distance is not None else "none")
