"""Geometry and edge cases of the simulator-free depth -> point-cloud pipeline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fixtures.depth_scene import BOX, calibration, depth_raw
from lerobot_pocketdp3.depth import DepthToPointCloud, PointCloudPipeline, box_from_values
from lerobot_pocketdp3.pointcloud import (
    CameraIntrinsics,
    CameraPose,
    CropBox,
    crop_to_box,
    depth_to_camera_points,
    depth_to_world_points,
    farthest_point_sampling,
    sample_fixed_size,
    thin_points,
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
@pytest.mark.parametrize("search_h", [0, 3, 4, 5])
def test_fps_search_height_keeps_the_start_and_the_points(n_points, search_h):
    """Another search tree (or none, 0: the C++ operator) from the same start: on a tie-free cloud, exactly the
    default's points, in order."""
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
    if search_h:
        assert not np.array_equal(farthest_point_sampling(pts, 128, h=search_h)[0], want[0])


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("fps_tree_height", 0, "a positive integer"),
        ("fps_search_height", -1, r"None or an integer >= 0 \(0: no tree\)"),
        ("fps_search_height", True, r"None or an integer >= 0 \(0: no tree\)"),
    ],
)
def test_pipeline_refuses_a_tree_height_out_of_range(field, value, message):
    intr = CameraIntrinsics.from_fovy(45.0, 8, 8)
    pose = CameraPose(position=(0, 0, 1), rotation=((1, 0, 0), (0, 1, 0), (0, 0, 1)))
    with pytest.raises(ValueError, match=rf"{field} must be {message}, got {field}={value}"):
        PointCloudPipeline(intr, pose, CropBox(low=(0, 0, 0), high=(1, 1, 1)), **{field: value})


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
    with pytest.raises(ValueError, match=r"FPS search tree height must be >= 0 \(0: no tree\), got -1"):
        farthest_point_sampling(pts, 64, search_h=-1)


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


# -- Back-projection restricted to each pixel's depth window of the box --------------------------------------------


def _look_at(position, seed: int) -> tuple[tuple[float, ...], ...]:
    """A rotation whose camera looks from ``position`` towards a point near the origin, with a random roll."""
    rng = np.random.default_rng(seed)
    back = np.asarray(position) - rng.uniform(-0.1, 0.1, size=3)  # camera +z points away from the target
    z = back / np.linalg.norm(back)
    x = np.cross(rng.normal(size=3), z)
    x /= np.linalg.norm(x)
    return tuple(tuple(row) for row in np.stack([x, np.cross(z, x), z], axis=1).tolist())


LOOK_DOWN = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # camera -z = world -z: rays parallel to faces


@pytest.mark.parametrize(
    ("position", "rotation"),
    [
        ((0.1, -0.2, 1.2), LOOK_DOWN),
        ((0.05, 0.02, 0.3), LOOK_DOWN),  # the camera inside the box
        ((1.1, 0.4, 0.9), _look_at((1.1, 0.4, 0.9), 0)),
        ((-0.7, 0.8, 0.6), _look_at((-0.7, 0.8, 0.6), 1)),
        ((0.2, 0.1, 0.25), _look_at((1.0, 0.5, 0.2), 2)),  # inside the box, tilted
    ],
)
def test_box_windows_give_the_dense_points_at_the_box_faces(position, rotation):
    """Depths that put each pixel's point on a box face, and a few float32 steps either side: the windowed
    back-projection keeps exactly the points of the dense one (every pixel transformed, then cropped)."""
    intr = CameraIntrinsics.from_fovy(70.0, width=41, height=31)  # odd sizes: the centre ray is axis-aligned
    pose = CameraPose(position=position, rotation=rotation)
    box = CropBox(low=(-0.3, -0.25, 0.0), high=(0.35, 0.3, 0.45))
    pipe = PointCloudPipeline(intr, pose, box)
    rng = np.random.default_rng(0)
    w = pipe.rays.reshape(-1, 3).astype(np.float64) @ pose.rotation_array.T  # world direction per pixel
    low, high = np.array(box.low), np.array(box.high)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (low - pose.position_array) / w, (high - pose.position_array) / w
    enter = np.nanmax(np.minimum(t1, t2), axis=1)
    leave = np.nanmin(np.maximum(t1, t2), axis=1)
    t = np.where(rng.random(len(w)) < 0.5, enter, leave)
    t = np.where(t > 0, t, leave)  # inside the box, the entry is behind the camera
    depth = np.abs(t).astype(np.float32)
    for _ in range(8):  # walk each depth a few float32 steps up or down
        step = rng.integers(-1, 2, size=depth.shape)
        depth = np.where(step > 0, np.nextafter(depth, np.float32(np.inf)), depth)
        depth = np.where(step < 0, np.nextafter(depth, np.float32(0)), depth)
    depth[rng.random(depth.shape) < 0.05] = np.nan
    depth[rng.random(depth.shape) < 0.03] = 0.0
    depth[rng.random(depth.shape) < 0.03] = -0.5
    depth[rng.random(depth.shape) < 0.03] = np.inf
    depth = depth.reshape(intr.height, intr.width)

    all_points = depth_to_world_points(depth, intr, pose, pipe.rays)
    dense = crop_to_box(all_points, box)
    windowed = pipe.world_points_in_box(depth)
    np.testing.assert_array_equal(windowed, dense)
    # The scene does probe the faces: kept points exactly on a bound and dropped ones just outside.
    lo32, hi32 = np.float32(box.low), np.float32(box.high)
    assert np.any((dense == lo32) | (dense == hi32))
    outside = np.maximum(lo32 - all_points, all_points - hi32).max(axis=1)
    assert np.any((outside > 0) & (outside < 1e-6))


def test_box_windows_transform_only_the_pixels_near_the_box():
    # A depth camera's frame: most pixels see the room far behind the box (here 5 m and the 65.535 m of a saturated
    # uint16 millimetre reading); only the pixels whose depth can land in the box are transformed.
    intr = CameraIntrinsics.from_fovy(60.0, width=64, height=48)
    pose = CameraPose(position=(0.0, 0.0, 1.0), rotation=IDENTITY)
    box = CropBox(low=(-0.2, -0.2, -0.01), high=(0.2, 0.2, 0.3))
    depth = np.full((48, 64), 5.0, dtype=np.float32)
    depth[::3] = 65.535
    depth[18:30, 26:38] = 0.8  # an object 0.2 m above the floor, inside the box
    pipe = PointCloudPipeline(intr, pose, box)
    points, depths = pipe.windows.back_project(depth)
    assert len(points) == 12 * 12 == np.count_nonzero(pipe.windows.inside(points, depths))
    np.testing.assert_array_equal(
        pipe.world_points_in_box(depth), crop_to_box(depth_to_world_points(depth, intr, pose), box)
    )


def test_box_windows_refuse_another_image_size():
    intr = CameraIntrinsics.from_fovy(60.0, width=8, height=6)
    pipe = PointCloudPipeline(intr, CameraPose((0.0, 0.0, 1.0), IDENTITY), CropBox((-1, -1, -1), (1, 1, 1)))
    with pytest.raises(ValueError, match="depth has 12 pixels but the windows are for 48"):
        pipe.windows.back_project(np.ones((3, 4), dtype=np.float32))


@pytest.mark.parametrize("stride", [1, 3, 4])
@pytest.mark.parametrize("source", ["raw uint16", "float mm"])
def test_depth_step_gives_the_dense_points(stride, source):
    """The depth step (windowed back-projection) against the stages it replaces: every kept pixel back-projected,
    cropped, thinned, sampled."""
    calib = calibration()
    conv = DepthToPointCloud.from_calibration(
        calibration=calib, box=box_from_values(BOX), n_points=128, pixel_stride=stride, max_points_before_fps=1024
    )
    for seed in range(2):
        raw = depth_raw(calib, seed=seed, offset=(0.03 * seed, -0.02))[..., 0]
        frame = raw if source == "raw uint16" else raw.astype(np.float32)
        metres = conv.metres(frame)
        dense = crop_to_box(depth_to_world_points(metres, conv.strided_intrinsics, conv.pose, conv.rays), conv.box)
        want = sample_fixed_size(thin_points(dense, 1024), 128)
        np.testing.assert_array_equal(conv.convert_frame(frame), want)


def test_depth_step_fps_search_height_is_an_option():
    calib = calibration()
    kwargs = {"calibration": calib, "box": box_from_values(BOX), "n_points": 128}
    frame = depth_raw(calib)[..., 0]
    default, lower = (
        DepthToPointCloud.from_calibration(**kwargs),
        DepthToPointCloud.from_calibration(**kwargs, fps_search_height=4),
    )
    assert default.fps_search_height is None
    want = default.convert_frame(frame)
    # The same start point either way; the rest is exact FPS from it (equal unless float32 ties part them).
    got = lower.convert_frame(frame)
    np.testing.assert_array_equal(got[0], want[0])
    assert len(np.unique(got, axis=0)) == 128
    none = DepthToPointCloud.from_calibration(**kwargs, fps_search_height=0).convert_frame(frame)
    np.testing.assert_array_equal(none[0], want[0])
    assert len(np.unique(none, axis=0)) == 128
    with pytest.raises(ValueError, match="fps_search_height must be None or an integer >= 0"):
        DepthToPointCloud.from_calibration(**kwargs, fps_search_height=-1)


# -- farthest point sampling with no tree: the C++ operator -----------------------------------------


def _fps_loop(points: np.ndarray, n: int, start: int) -> list[int]:
    """Exact FPS as the operator's contract states it, in float32: the squared distance summed x, y, z in that
    order; the next point the first of the farthest; a chosen point never again."""
    nearest = np.full(len(points), np.inf, dtype=np.float32)
    chosen = [start]
    nearest[start] = -1
    for _ in range(n - 1):
        diff = points - points[chosen[-1]]
        squared = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
        nearest = np.where(nearest < 0, nearest, np.minimum(nearest, squared))
        chosen.append(int(np.argmax(nearest)))
        nearest[chosen[-1]] = -1
    return chosen


def _fps_op():
    from lerobot_pocketdp3.network import native

    return native.farthest_point_sampling_op()


@pytest.mark.parametrize(
    ("cloud", "n", "start"),
    [
        ("uniform", 64, 0),
        ("uniform", 300, 123),
        ("grid", 200, 5),  # every distance a small integer: ties at every step, broken by the first index
        ("repeated", 50 * 6, 7),  # 50 points, each 6 times: the last steps choose among distance-0 copies
        ("short", 17, 16),  # fewer points than the operator's 16-point blocks, one padded block
        ("short", 1, 3),
    ],
)
def test_fps_operator_is_the_plain_loop(cloud, n, start):
    """The operator's indices are the plain loop's, ties and copies included, each point at most once."""
    import torch

    rng = np.random.default_rng(len(cloud) + n)
    if cloud == "uniform":
        pts = rng.uniform(-1, 1, size=(1000, 3))
    elif cloud == "grid":
        pts = np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1).reshape(-1, 3)
    elif cloud == "repeated":
        pts = np.repeat(rng.normal(size=(50, 3)), 6, axis=0)
    else:
        pts = rng.normal(size=(17, 3))
    pts = pts.astype(np.float32)
    got = _fps_op()(torch.from_numpy(pts), n, start)
    assert got.dtype == torch.int64 and got.shape == (n,)
    assert got.tolist() == _fps_loop(pts, n, start)
    assert len(set(got.tolist())) == n


@pytest.mark.parametrize(
    ("points", "n", "start", "message"),
    [
        (np.zeros((10, 3), np.float64), 4, 0, "needs float32 points"),
        (np.zeros((10, 2), np.float32), 4, 0, r"shape \(M, 3\)"),
        (np.zeros((10, 3), np.float32), 11, 0, "cannot sample 11 points from a cloud of 10"),
        (np.zeros((10, 3), np.float32), 0, 0, "cannot sample 0 points"),
        (np.zeros((10, 3), np.float32), 4, 10, r"start index must be in \[0, 10\), got 10"),
        (np.array([[0, 0, 0], [1, np.nan, 0], [2, 0, 0]], np.float32), 2, 0, "finite points.*at point 1"),
    ],
)
def test_fps_operator_refuses_bad_input_with_one_error(points, n, start, message):
    import torch

    with pytest.raises(RuntimeError, match=message):
        _fps_op()(torch.from_numpy(points), n, start)


def test_fps_without_a_tree_falls_back_to_the_tree_with_one_warning(monkeypatch, caplog):
    """Where the C++ operator cannot be built, search height 0 searches the height-h tree (the default's points)
    and says so once; where it can, it says nothing (the cached check cleared around the test)."""
    import logging

    from lerobot_pocketdp3.network import native

    pts = np.random.default_rng(5).uniform(size=(900, 3)).astype(np.float32)
    want = farthest_point_sampling(pts, 64)

    def fail():
        raise native.NativeBuildError("no C++ compiler found (test)")

    native.farthest_point_sampling_available.cache_clear()
    monkeypatch.setattr(native, "farthest_point_sampling_op", fail)
    try:
        with caplog.at_level(logging.WARNING, logger="lerobot_pocketdp3.network.native"):
            for _ in range(3):
                np.testing.assert_array_equal(farthest_point_sampling(pts, 64, search_h=0), want)
    finally:
        native.farthest_point_sampling_available.cache_clear()
    warnings = [r.getMessage() for r in caplog.records if "could not build its C++ operators" in r.getMessage()]
    assert len(warnings) == 1 and "fps_search_height=0" in warnings[0]
    monkeypatch.undo()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="lerobot_pocketdp3.network.native"):
        farthest_point_sampling(pts, 64, search_h=0)
    assert not caplog.records
