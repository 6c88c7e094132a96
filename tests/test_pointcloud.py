"""Point clouds: unprojection geometry, numpy == Open3D, crop/extrinsics, voxel means, FPS, padding,
determinism, a real Ouster OS1-64 PointCloud2, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from any2policy.common.errors import ConfigError, DataError
from any2policy.data.pointcloud import (
    PointCloudConfig,
    depth_to_points,
    farthest_point_indices,
    process_points,
    unproject,
    voxel_downsample,
)

K = np.array([[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]])  # a 32x24 camera


def scene(h=24, w=32, seed=0):
    """A tilted plane 0.5-0.8 m away with a box in front, colour = pixel position; a few holes."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w]
    depth = (0.5 + 0.3 * v / h).astype(np.float32)
    depth[8:14, 10:18] = 0.4
    depth[rng.random((h, w)) < 0.05] = 0.0
    depth[0, 0] = np.nan
    rgb = np.stack([u * 8, v * 10, np.full_like(u, 200)], -1).astype(np.uint8)
    return depth, rgb


def test_unprojection_matches_the_pinhole_model():
    depth, rgb = scene()
    xyz, col = unproject(depth, K, rgb)
    v, u = np.nonzero((depth > 0.05) & np.isfinite(depth))
    z = depth[v, u]
    expected = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    np.testing.assert_allclose(xyz, expected, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(col, rgb[v, u])


def test_open3d_unprojection_equals_numpy_with_colour_kept():
    depth, rgb = scene()
    a_xyz, a_rgb = unproject(depth, K, rgb, PointCloudConfig(method="numpy"))
    b_xyz, b_rgb = unproject(depth, K, rgb, PointCloudConfig(method="open3d"))
    np.testing.assert_allclose(a_xyz, b_xyz, atol=1e-6)
    np.testing.assert_array_equal(a_rgb, b_rgb)  # not grey: convert_rgb_to_intensity=False
    # no FPS here: 1e-7 float differences would break FPS ties between equidistant plane points
    a, ma = depth_to_points(depth, K, rgb, PointCloudConfig(num_points=1024, voxel_size=0.0, method="numpy"))
    b, mb = depth_to_points(depth, K, rgb, PointCloudConfig(num_points=1024, voxel_size=0.0, method="open3d"))
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_array_equal(ma, mb)


def test_output_is_fixed_size_float32_xyz_rgb01_and_deterministic():
    depth, rgb = scene()
    cfg = PointCloudConfig(num_points=64, voxel_size=0.0, seed=3)
    pts, mask = depth_to_points(depth, K, rgb, cfg)
    assert pts.shape == (64, 6) and pts.dtype == np.float32 and mask.shape == (64,) and mask.dtype == bool
    assert mask.all()
    assert 0.0 <= pts[:, 3:].min() and pts[:, 3:].max() <= 1.0
    again, _ = depth_to_points(depth, K, rgb, cfg)
    np.testing.assert_array_equal(pts, again)
    other, _ = depth_to_points(depth, K, rgb, PointCloudConfig(num_points=64, voxel_size=0.0, seed=4))
    assert not np.array_equal(pts, other)  # the seed picks the FPS start point
    # every sampled point is a real pixel of the frame with its own colour
    xyz, col = unproject(depth, K, rgb)
    lookup = {tuple(p): tuple(c) for p, c in zip(np.round(xyz, 6), col)}
    for p in pts:
        assert lookup[tuple(np.round(p[:3], 6))] == tuple(np.round(p[3:] * 255).astype(np.uint8))


def test_fewer_points_than_n_are_padded_with_zeros_and_masked():
    depth, rgb = scene()
    cfg = PointCloudConfig(num_points=2048, voxel_size=0.0)
    pts, mask = depth_to_points(depth, K, rgb, cfg)
    n_valid = int(((depth > 0.05) & np.isfinite(depth)).sum())
    assert mask.sum() == n_valid < 2048
    assert mask[:n_valid].all() and not mask[n_valid:].any()
    assert not pts[~mask].any()
    empty, empty_mask = depth_to_points(np.zeros((24, 32), np.float32), K, None, cfg)
    assert not empty_mask.any() and not empty.any()


def test_a_cloud_without_colour_has_no_colour_channels():
    depth, rgb = scene()
    cfg = PointCloudConfig(num_points=256, voxel_size=0.0)
    coloured, m1 = depth_to_points(depth, K, rgb, cfg)
    plain, m2 = depth_to_points(depth, K, None, cfg)
    assert coloured.shape == (256, 6) and plain.shape == (256, 3)
    np.testing.assert_array_equal(plain, coloured[:, :3])  # the same points, only the colour dropped
    np.testing.assert_array_equal(m1, m2)


def test_crop_keeps_only_the_workspace_and_extrinsics_apply_first():
    depth, rgb = scene()
    # camera frame: the box at 0.4 m is the only thing nearer than 0.45 m
    cfg = PointCloudConfig(num_points=256, voxel_size=0.0, crop_min=(-1, -1, 0.0), crop_max=(1, 1, 0.45))
    pts, mask = depth_to_points(depth, K, rgb, cfg)
    assert mask.sum() == int((depth == np.float32(0.4)).sum())
    np.testing.assert_allclose(pts[mask, 2], 0.4, atol=1e-6)
    # world frame: camera 1 m above the table looking down (z_world = 1 - z_cam); same crop in world
    T = np.array([[1, 0, 0, 0.2], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]], float)
    world = PointCloudConfig(num_points=256, voxel_size=0.0, crop_min=(-1, -1, 0.55), crop_max=(1, 1, 2))
    wpts, wmask = depth_to_points(depth, K, rgb, world, extrinsics=T)
    assert wmask.sum() == mask.sum()
    np.testing.assert_allclose(wpts[wmask, 2], 0.6, atol=1e-6)
    np.testing.assert_allclose(np.sort(wpts[wmask, 0]), np.sort(pts[mask, 0] + 0.2), atol=1e-6)


def test_voxel_downsample_averages_points_and_colours_per_cell():
    xyz = np.array([[0.001, 0.001, 0.001], [0.003, 0.002, 0.004], [0.012, 0, 0], [-0.004, 0, 0]], np.float32)
    rgb = np.array([[0, 0, 0], [100, 50, 10], [255, 255, 255], [7, 7, 7]], np.uint8)
    out, col = voxel_downsample(xyz, rgb, 0.005)
    assert len(out) == 3
    expected = {(0.002, 0.0015, 0.0025): (50, 25, 5), (0.012, 0.0, 0.0): (255, 255, 255),
                (-0.004, 0.0, 0.0): (7, 7, 7)}  # negative coordinates get their own cell
    for p, c in expected.items():
        row = np.flatnonzero(np.abs(out - np.array(p, np.float32)).max(1) < 1e-6)
        assert len(row) == 1, p
        assert tuple(col[row[0]]) == c


def test_voxel_grid_matches_open3d_cell_count_on_a_dense_cloud():
    import open3d as o3d

    rng = np.random.default_rng(0)
    # Open3D's grid starts half a voxel below the cloud's minimum; a minimum at 0.005 puts its
    # cell boundaries on multiples of 0.01, where ours are
    xyz = rng.uniform(0.0051, 0.0999, size=(20000, 3)).astype(np.float32)
    xyz[0] = 0.005
    ours, _ = voxel_downsample(xyz, None, 0.01)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    theirs = np.asarray(pcd.voxel_down_sample(0.01).points)
    assert len(ours) == len(theirs)
    np.testing.assert_allclose(np.sort(ours.sum(1)), np.sort(theirs.sum(1)), atol=1e-5)


def test_farthest_point_sampling_covers_the_cloud_better_than_random():
    rng = np.random.default_rng(1)
    # a dense cluster plus a sparse far blob: FPS must reach the blob, random sampling mostly misses it
    xyz = np.concatenate([rng.normal(0, 0.01, (5000, 3)), rng.normal(1, 0.01, (20, 3))]).astype(np.float32)
    idx = farthest_point_indices(xyz, 32, seed=0)
    assert len(np.unique(idx)) == 32
    assert (idx >= 5000).any()

    def coverage(sel):  # farthest any point is from the sample
        d = np.linalg.norm(xyz[:, None, :] - xyz[sel][None], axis=2)
        return d.min(1).max()

    random_idx = rng.choice(len(xyz), 32, replace=False)
    assert coverage(idx) < coverage(random_idx)


def read_ouster_cloud(path):
    from mcap.reader import make_reader
    from mcap_ros1.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, _, _, msg in reader.iter_decoded_messages(topics=["/os1_cloud_node/points"]):
            offsets = {fld.name: fld.offset for fld in msg.fields}
            dt = np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3,
                           "offsets": [offsets["x"], offsets["y"], offsets["z"]], "itemsize": msg.point_step})
            pts = np.frombuffer(msg.data, dtype=dt)
            return np.stack([pts["x"], pts["y"], pts["z"]], 1), msg.height * msg.width
    raise AssertionError("no PointCloud2 in the Ouster recording")


def test_real_ouster_pointcloud2_becomes_a_fixed_size_cloud(real_data):
    xyz, n_raw = read_ouster_cloud(real_data / "ouster_os1_mcap" / "ouster_os1_64.mcap")
    assert n_raw == 64 * 2048
    returns = np.isfinite(xyz).all(1) & (np.linalg.norm(xyz, axis=1) > 0.1)
    cfg = PointCloudConfig(num_points=1024, voxel_size=0.05, crop_min=(-20, -20, -3), crop_max=(20, 20, 3))
    pts, mask = process_points(xyz[returns], None, cfg)
    assert pts.shape == (1024, 3) and mask.all()  # no colour in this cloud: xyz only
    inside = pts
    assert (np.abs(inside[:, :2]) <= 20).all() and (np.abs(inside[:, 2]) <= 3).all()
    # FPS spreads the sample over the whole scan, not one dense patch near the sensor
    extent = inside.max(0) - inside.min(0)
    assert extent[0] > 10 and extent[1] > 10
    # the same config on the same scan gives the same cloud
    np.testing.assert_array_equal(pts, process_points(xyz[returns], None, cfg)[0])


def test_bad_inputs_and_configs_are_clear_errors():
    depth, rgb = scene()
    with pytest.raises(DataError, match=r"depth must be \[H, W\]"):
        depth_to_points(np.zeros((2, 3, 4), np.float32), K)
    with pytest.raises(DataError, match="does not match depth"):
        depth_to_points(depth, K, rgb[:10])
    with pytest.raises(DataError, match="positive focal"):
        depth_to_points(depth, np.zeros((3, 3)))
    with pytest.raises(DataError, match="4x4"):
        depth_to_points(depth, K, rgb, extrinsics=np.eye(3))
    with pytest.raises(ConfigError, match="method"):
        PointCloudConfig(method="pcl")
    with pytest.raises(ConfigError, match="below max"):
        PointCloudConfig(crop_min=(0, 0, 1), crop_max=(1, 1, 0))
    with pytest.raises(ConfigError, match="both min and max"):
        PointCloudConfig(crop_min=(0, 0, 0))
    with pytest.raises(ConfigError, match="num_points"):
        PointCloudConfig(num_points=0)


@pytest.mark.parametrize("m, n", [(2, 1), (3, 2), (33, 32), (40, 33)])
def test_fps_on_clouds_smaller_than_the_kd_tree_buckets(m, n):
    xyz = np.random.default_rng(m).random((m, 3)).astype(np.float32)
    idx = farthest_point_indices(xyz, n)
    assert len(idx) == n and len(np.unique(idx)) == n


def test_repeated_points_become_padding_not_duplicates():
    xyz = np.zeros((50, 3), np.float32)
    xyz[:3] = np.eye(3)  # 4 distinct positions, 47 copies of the origin
    pts, mask = process_points(xyz, None, PointCloudConfig(num_points=10, voxel_size=0.0))
    assert 4 <= mask.sum() < 10
    assert len(np.unique(np.flatnonzero(mask))) == mask.sum() and not pts[~mask].any()
    pts, mask = process_points(xyz, None, PointCloudConfig(num_points=10, voxel_size=0.01))
    assert mask.sum() == 4  # the voxel grid merges the copies first


def test_workspace_crop_is_numpys_all_of_the_six_comparisons():
    """The crop's per-column test keeps exactly the points that ``np.all(lo <= xyz <= hi, axis=1)`` keeps,
    points on the box faces and non-finite coordinates included."""
    from any2policy.data.pointcloud import _inside

    rng = np.random.default_rng(5)
    lo, hi = np.array([-0.4, 0.3, -0.01], np.float32), np.array([0.4, 1.0, 0.45], np.float32)
    xyz = rng.uniform(-1, 1.5, (5000, 3)).astype(np.float32)
    xyz[:50] = np.where(rng.random((50, 3)) < 0.5, lo, hi)  # exactly on a face or corner
    xyz[50:60, 1] = np.nan
    xyz[60:70, 2] = np.inf
    np.testing.assert_array_equal(_inside(xyz, lo, hi), np.all((xyz >= lo) & (xyz <= hi), axis=1))
