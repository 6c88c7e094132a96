"""The bird's-eye metric map (issue 29): known 3-D points land in their cells for a known camera, grid
features and colour are pooled from the pixels that fall in a cell, the depth and point-cloud paths agree,
and a real Ouster scan rasterises with each point in its cell."""

from __future__ import annotations

import numpy as np
import pytest
from _synth_modalities import read_ouster

from any2policy.common.errors import ConfigError, DataError
from any2policy.data.bev import BevConfig, cell_centres, cell_of, lift_to_bev, points_to_bev
from any2policy.data.pointcloud import PointCloudConfig, transform_points, unproject

H = W = 128
K = np.array([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]])
# the camera 1 m above the table near (0, 0.65), looking straight down: optical x -> world x, y -> -y, z -> -z.
# Off the round numbers, so that the 1 cm pixel footprint does not put table points exactly on cell edges.
CAM = np.array([[1.0, 0, 0, 0.0033], [0, -1, 0, 0.6517], [0, 0, -1, 1.0], [0, 0, 0, 1]])
BOX = ((0.1, 0.2), (0.7, 0.8), 0.1)  # x range, y range, height (m)
CFG = BevConfig()  # x -0.4..0.4, y 0.3..1.0, z -0.01..0.45, 5 cm cells: 16 x 14


def table_scene() -> tuple[np.ndarray, np.ndarray]:
    """Depth [H, W] of the table (z = 0) with a solid 10 cm box on it, ray-cast; rgb: the box red, the table grey."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    # each pixel's ray in the world, scaled so that depth (optical z) is the ray parameter t
    d = np.stack([(u - 64) / 100, (v - 64) / 100, np.ones_like(u)], -1) @ CAM[:3, :3].T
    origin = CAM[:3, 3]
    lo = np.array([BOX[0][0], BOX[1][0], 0.0])
    hi = np.array([BOX[0][1], BOX[1][1], BOX[2]])
    with np.errstate(divide="ignore", invalid="ignore"):  # slab test: rays parallel to a face divide by 0
        t1, t2 = (lo - origin) / d, (hi - origin) / d
    t_near, t_far = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
    hit = (t_near <= t_far) & (t_far > 0)
    depth = np.where(hit, t_near, 1.0)  # the table is 1 m below the camera along its axis
    rgb = np.full((H, W, 3), 128, np.uint8)
    rgb[hit] = (255, 0, 0)
    return depth.astype(np.float32), rgb


def test_config_shape_and_cell_centres():
    assert CFG.shape == (16, 14)
    c = cell_centres(CFG)
    assert c.shape == (16, 14, 2) and np.allclose(c[0, 0], (-0.375, 0.325)) and np.allclose(c[15, 13], (0.375, 0.975))
    idx, inside = cell_of(np.array([[0.125, 0.725, 0.1], [0.125, 0.725, 0.5], [-0.41, 0.5, 0.0]], np.float32), CFG)
    assert idx[0] == 10 * 14 + 8 and inside.tolist() == [True, False, False]  # above the box top, off the map
    with pytest.raises(ConfigError, match="bev.x"):
        BevConfig(x=(1, 1))
    with pytest.raises(ConfigError, match="bev.cell"):
        BevConfig(cell=0)


def test_a_known_camera_puts_the_box_in_its_cells_with_its_height_colour_and_patch():
    depth, rgb = table_scene()
    g = 9
    grid = np.eye(g * g, dtype=np.float32).reshape(g, g, g * g)  # patch k's feature = one-hot k
    bev = lift_to_bev(depth, K, CAM, CFG, grid=grid, rgb=rgb)
    assert bev.shape == (16, 14, 81 + 3 + 2)
    occ, height, col = bev[..., -2], bev[..., -1], bev[..., 81:84]
    # the whole table is seen: every cell holds points
    assert (occ > 0).all()
    # the box spans x 0.1..0.2 = cells 10-11 ((0.1 + 0.4) / 0.05 = 10) and y 0.7..0.8 = cells 8-9
    box_cells = [(10, 8), (10, 9), (11, 8), (11, 9)]
    for i, j in box_cells:
        assert height[i, j] == pytest.approx(BOX[2] - CFG.z[0], abs=1e-5)  # the box top, above the map floor
        assert np.allclose(col[i, j], (1, 0, 0), atol=1e-6)  # only box points: the box hides the table under it
    far = height[:8, :5]
    assert np.allclose(far, -CFG.z[0], atol=1e-5) and np.allclose(col[:8, :5], 128 / 255, atol=1e-6)
    # the features of cell (10, 8) are those of the image patches its pixels fall in: the centre of the
    # cell's box top (0.125, 0.725, 0.1) projects to pixel (u, v) = (77.5, 55.9), patch row 3, column 5
    feat = bev[10, 8, :81]
    assert feat.sum() == pytest.approx(1.0, abs=1e-5) and int(np.argmax(feat)) == 3 * 9 + 5


def test_the_depth_and_the_point_cloud_paths_give_the_same_map():
    depth, rgb = table_scene()
    xyz, col = unproject(depth, K, rgb, PointCloudConfig(depth_min=CFG.depth_min, depth_max=CFG.depth_max))
    # the same transform as the depth path: the box's walls lie on cell edges, where another rounding
    # puts a point on the other side
    world = transform_points(xyz, CAM)
    a = lift_to_bev(depth, K, CAM, CFG, rgb=rgb)
    b = points_to_bev(world, CFG, feats=col / 255.0)
    np.testing.assert_allclose(a, b, atol=1e-5)
    with pytest.raises(DataError, match="not registered"):
        lift_to_bev(depth, K, CAM, CFG, rgb=rgb[:64])
    with pytest.raises(DataError, match="grid features"):
        lift_to_bev(depth, K, CAM, CFG, grid=np.zeros((9, 8, 4)))


def test_a_real_ouster_scan_rasterises_with_each_point_in_its_cell(real_data):
    xyz = read_ouster(real_data)["clouds"][0][1]
    xyz = xyz[np.isfinite(xyz).all(1) & (np.linalg.norm(xyz, axis=1) > 0.3)]  # the scan's returns
    cfg = BevConfig(x=(-10, 10), y=(-10, 10), z=(-3, 3), cell=0.5)
    bev = points_to_bev(xyz, cfg)
    assert bev.shape == (40, 40, 2)
    count, height = np.expm1(bev[..., 0]), bev[..., 1]
    # counted independently: every point of the box in the cell floor((x + 10) / 0.5), floor((y + 10) / 0.5)
    inside = (np.abs(xyz[:, 0]) < 10) & (np.abs(xyz[:, 1]) < 10) & (np.abs(xyz[:, 2]) <= 3)
    i, j = np.floor((xyz[inside, 0] + 10) / 0.5).astype(int), np.floor((xyz[inside, 1] + 10) / 0.5).astype(int)
    want = np.zeros((40, 40))
    np.add.at(want, (i, j), 1)
    np.testing.assert_allclose(count, want, rtol=1e-5)
    top = np.zeros((40, 40))
    np.maximum.at(top, (i, j), xyz[inside, 2] + 3)
    np.testing.assert_allclose(height, top, atol=1e-5)
    # a real scan: nearly all of its 45 k returns within 10 m, densest next to the sensor (half of them lie
    # within 1.5 m of it), spread over hundreds of cells
    assert inside.mean() > 0.95 and (count > 0).sum() > 200
    peak = np.unravel_index(np.argmax(count), count.shape)
    assert np.linalg.norm(cell_centres(cfg)[peak]) < 2.0
