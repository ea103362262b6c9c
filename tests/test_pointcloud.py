"""Geometry and edge cases of the simulator-free depth -> point-cloud pipeline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lerobot_pocketdp3.pointcloud import (
    CameraIntrinsics,
    CameraPose,
    CropBox,
    PointCloudPipeline,
    crop_to_box,
    depth_to_camera_points,
    depth_to_world_points,
    farthest_point_sampling,
    sample_fixed_size,
)

IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def test_from_fovy_focal_length_and_centre():
    intr = CameraIntrinsics.from_fovy(90.0, width=6, height=4)
    assert intr.fx == pytest.approx(2.0)  # 4 / (2 tan 45 deg)
    assert intr.fy == pytest.approx(2.0)
    assert (intr.cx, intr.cy) == (2.5, 1.5)


def test_plane_at_known_distance_gives_exact_points():
    # A fronto-parallel plane 2 m in front of a camera: every pixel back-projects to z = -2 and
    # x, y on the regular grid (u - cx) * d / f, -(v - cy) * d / f, row 0 being the top (y > 0).
    intr = CameraIntrinsics(fx=4.0, fy=4.0, cx=1.5, cy=1.0, width=4, height=3)
    depth = np.full((3, 4), 2.0, dtype=np.float32)
    cam = depth_to_camera_points(depth, intr)
    expected = np.array(
        [[(u - 1.5) * 0.5, -(v - 1.0) * 0.5, -2.0] for v in range(3) for u in range(4)], dtype=np.float32
    )
    np.testing.assert_allclose(cam, expected, atol=1e-6)
    assert cam.dtype == np.float32
    assert cam[0, 1] > 0  # top row is up


def test_pose_maps_plane_to_world():
    # Camera at (0, 0, 1) looking straight down (camera -z = world -z): the plane at depth 1 is the
    # floor z = 0, and the image's up direction (camera +y) is world +y.
    intr = CameraIntrinsics.from_fovy(60.0, width=8, height=8)
    pose = CameraPose(position=(0.0, 0.0, 1.0), rotation=IDENTITY)
    pts = depth_to_world_points(np.ones((8, 8)), intr, pose)
    assert pts.shape == (64, 3)
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-6)
    half_width = math.tan(math.radians(30.0)) * (7 / 8)  # outermost pixel centres
    assert pts[:, 0].max() == pytest.approx(half_width, rel=1e-5)
    assert pts[0, 1] == pytest.approx(half_width, rel=1e-5)  # row 0 is the top: +y


def test_pose_rotation_is_applied_camera_to_world():
    # Camera at the origin looking along world +x: camera -z -> world +x, camera +y -> world +z,
    # camera +x -> world -y. Columns of the rotation are the camera axes in world coordinates.
    rot = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    pose = CameraPose.from_arrays(np.zeros(3), rot)
    intr = CameraIntrinsics(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=1, height=1)
    pts = depth_to_world_points(np.array([[3.0]]), intr, pose)
    np.testing.assert_allclose(pts, [[3.0, 0.0, 0.0]], atol=1e-6)


def test_invalid_depth_pixels_are_dropped():
    intr = CameraIntrinsics.from_fovy(45.0, width=3, height=2)
    depth = np.array([[1.0, np.nan, 0.0], [np.inf, -1.0, 2.0]])
    assert depth_to_camera_points(depth, intr).shape == (2, 3)


def test_depth_shape_mismatch_is_an_error():
    intr = CameraIntrinsics.from_fovy(45.0, width=3, height=2)
    with pytest.raises(ValueError, match=r"\(H, W\) = \(2, 3\)"):
        depth_to_camera_points(np.ones((3, 2)), intr)


def test_crop_is_inclusive_and_axis_aligned():
    pts = np.array([[0, 0, 0], [1, 1, 1], [1.01, 0, 0], [0.5, -0.1, 0.5]], dtype=np.float32)
    out = crop_to_box(pts, CropBox(low=(0, 0, 0), high=(1, 1, 1)))
    np.testing.assert_array_equal(out, pts[:2])


def test_bad_box_is_an_error():
    with pytest.raises(ValueError, match="low < high"):
        CropBox(low=(0, 0, 1), high=(1, 1, 1))


def test_fps_small_clouds_and_exact_size():
    pts = np.random.default_rng(1).normal(size=(5, 3)).astype(np.float32)
    np.testing.assert_array_equal(farthest_point_sampling(pts, 5), pts)
    assert farthest_point_sampling(pts, 1).shape == (1, 3)
    with pytest.raises(ValueError, match="cannot sample 6 points from a cloud of 5"):
        farthest_point_sampling(pts, 6)


def test_fps_is_deterministic_and_spreads_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(4000, 3)).astype(np.float32)
    a = farthest_point_sampling(pts, 64)
    b = farthest_point_sampling(pts, 64)
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a, axis=0)) == 64

    # Spread: the closest pair of FPS points is far apart compared with 64 random points.
    def min_gap(x):
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        return d[~np.eye(len(x), dtype=bool)].min()

    assert min_gap(a) > 2 * min_gap(pts[:64])


def _min_sq_dist(points, chosen):
    return ((points[:, None, :] - chosen[None]) ** 2).sum(-1).min(1)


@pytest.mark.parametrize("n_points", [700, 2500, 5000])
@pytest.mark.parametrize("search_h", [3, 4, 5])
def test_fps_search_height_keeps_the_start_and_the_points(n_points, search_h):
    """Another search tree from the same start: on a tie-free cloud, exactly the default's points, in order."""
    pts = np.random.default_rng(n_points).uniform(-1, 1, size=(n_points, 3)).astype(np.float32) * [1.0, 0.4, 0.7]
    want = farthest_point_sampling(pts, 128)
    got = farthest_point_sampling(pts, 128, search_h=search_h)
    np.testing.assert_array_equal(got, want)
    # and it is farthest point sampling: each next point is the farthest from those before it
    pts32 = pts.astype(np.float32)
    for k in (1, 17, 127):
        d = _min_sq_dist(pts32, got[:k])
        np.testing.assert_allclose(_min_sq_dist(got[k : k + 1], got[:k]), d.max(), rtol=1e-6)
    # a plain other height starts elsewhere: the start is what search_h keeps
    assert not np.array_equal(farthest_point_sampling(pts, 128, h=search_h)[0], want[0])


@pytest.mark.parametrize("field", ["fps_tree_height", "fps_search_height"])
def test_pipeline_refuses_a_tree_height_below_one(field):
    intr = CameraIntrinsics.from_fovy(45.0, 8, 8)
    pose = CameraPose(position=(0, 0, 1), rotation=((1, 0, 0), (0, 1, 0), (0, 0, 1)))
    with pytest.raises(ValueError, match=rf"{field} must be at least 1, got 0"):
        PointCloudPipeline(intr, pose, CropBox(low=(0, 0, 0), high=(1, 1, 1)), **{field: 0})


def test_fps_search_height_falls_back_when_the_start_moves(monkeypatch):
    """If the search tree did not keep the start at its first place, the plain call's points are returned."""
    import fpsample

    pts = np.random.default_rng(3).uniform(size=(1000, 3)).astype(np.float32)
    want = farthest_point_sampling(pts, 64)
    real = fpsample.bucket_fps_kdline_sampling

    def start_moved(cloud, n, h, start_idx):
        idx = np.asarray(real(cloud, n, h=h, start_idx=start_idx))
        return idx[::-1].copy() if h == 4 and n > 1 else idx  # the search tree's first point is not index 0

    monkeypatch.setattr(fpsample, "bucket_fps_kdline_sampling", start_moved)
    np.testing.assert_array_equal(farthest_point_sampling(pts, 64, search_h=4), want)
    with pytest.raises(ValueError, match="FPS search tree height must be >= 1, got 0"):
        farthest_point_sampling(pts, 64, search_h=0)


def test_few_points_are_repeated_not_zero_padded():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.2, 0.3, 0.4]])
    out = sample_fixed_size(pts, 12, min_points=5)
    assert out.shape == (12, 3) and out.dtype == np.float32
    # Point i of the output is input point i mod 5: nothing invented, no zeros.
    np.testing.assert_array_equal(out, pts.astype(np.float32)[np.arange(12) % 5])


def test_too_few_points_is_a_clear_error():
    box = CropBox(low=(0, 0, 0), high=(1, 1, 1))
    with pytest.raises(ValueError, match=r"only 3 points inside the crop box x \[0, 1\].*minimum of 8"):
        sample_fixed_size(np.zeros((3, 3)), 512, min_points=8, box=box)


def test_pipeline_all_points_cropped_away_names_count_and_box():
    intr = CameraIntrinsics.from_fovy(60.0, width=16, height=16)
    pose = CameraPose(position=(0.0, 0.0, 1.0), rotation=IDENTITY)
    box = CropBox(low=(-1.0, -1.0, 0.5), high=(1.0, 1.0, 0.9))  # above the floor the camera sees
    pipe = PointCloudPipeline(intr, pose, box, n_points=32)
    with pytest.raises(ValueError, match=r"only 0 points inside the crop box x \[-1, 1\]"):
        pipe(np.ones((16, 16), dtype=np.float32))


def test_pipeline_end_to_end_shape_and_dtype():
    intr = CameraIntrinsics.from_fovy(60.0, width=64, height=64)
    pose = CameraPose(position=(0.0, 0.0, 1.0), rotation=IDENTITY)
    box = CropBox(low=(-0.2, -0.2, -0.01), high=(0.2, 0.2, 0.01))
    out = PointCloudPipeline(intr, pose, box, n_points=100)(np.ones((64, 64), dtype=np.float32))
    assert out.shape == (100, 3) and out.dtype == np.float32
    assert np.all(np.abs(out[:, :2]) <= 0.2 + 1e-6)
    assert len(np.unique(out, axis=0)) == 100  # enough points survive: no repeats
