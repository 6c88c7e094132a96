"""A bird's-eye metric map (BEVBert's local map) from depth + camera pose, or from a native point cloud.

    cfg = BevConfig(x=(-0.4, 0.4), y=(0.3, 1.0), z=(-0.01, 0.45), cell=0.05)         # 16 x 14 cells
    bev = lift_to_bev(depth_m, K, extrinsics, cfg, grid=image_grid_features, rgb=rgb)  # depth camera
    bev = points_to_bev(xyz, cfg, feats=None)                                          # lidar, PointCloud2

Each valid depth pixel is unprojected with the camera's intrinsics ``K``, moved into the map frame with the
camera->map ``extrinsics``, and dropped into the top-down cell ``(i, j) = floor((x - x0) / cell),
floor((y - y0) / cell)`` when it lies inside the box ``x, y, z``. Per cell the map holds

* the mean of the features the cell's pixels carry: the frozen image encoder's grid feature of the patch
  each pixel falls in (``grid [g, g, D]``, e.g. the 9 x 9 tokens), then the mean rgb in 0..1 when ``rgb`` is
  given;
* occupancy: ``log1p(points in the cell)`` (scale-free across sensors and resolutions);
* height: the highest point's z above the box floor, in metres (0 for an empty cell).

The result is ``[nx, ny, D (+3) + 2]`` float32, channels in that order; ``cell_centres(cfg)`` gives each
cell's metric (x, y) for position embeddings. The grid-feature pooling is one ``bincount`` over
(map cell, image patch) pairs and one ``[cells, g*g] @ [g*g, D]`` product, so its cost does not grow with D
per pixel (``benchmarks/bev.py`` prints ms per frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from any2policy.common.errors import ConfigError, DataError
from any2policy.data.pointcloud import pixel_points, transform_points


@dataclass(frozen=True)
class BevConfig:
    """The map's box in the map frame (metres) and its cell size; the defaults cover the suite's table."""

    x: tuple[float, float] = (-0.4, 0.4)
    y: tuple[float, float] = (0.3, 1.0)
    z: tuple[float, float] = (-0.01, 0.45)  # points below or above are left out (the floor, the ceiling)
    cell: float = 0.05
    depth_min: float = 0.05  # metres; nearer depth pixels are no return
    depth_max: float = 10.0

    def __post_init__(self) -> None:
        for name in ("x", "y", "z"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ConfigError(f"bev.{name}: the range ({lo}, {hi}) is empty")
        if not self.cell > 0:
            raise ConfigError(f"bev.cell must be > 0, got {self.cell}")

    @property
    def shape(self) -> tuple[int, int]:
        """(nx, ny): cells along x and y (a partial last cell counts)."""
        return (int(np.ceil((self.x[1] - self.x[0]) / self.cell - 1e-9)),
                int(np.ceil((self.y[1] - self.y[0]) / self.cell - 1e-9)))


def cell_centres(cfg: BevConfig) -> np.ndarray:
    """``[nx, ny, 2]`` metric (x, y) of every cell's centre."""
    nx, ny = cfg.shape
    cx = cfg.x[0] + (np.arange(nx) + 0.5) * cfg.cell
    cy = cfg.y[0] + (np.arange(ny) + 0.5) * cfg.cell
    return np.stack(np.meshgrid(cx, cy, indexing="ij"), -1).astype(np.float32)


def cell_of(xyz: np.ndarray, cfg: BevConfig) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell index ``i * ny + j`` of each point ``[M, 3]``, and which points lie inside the box."""
    nx, ny = cfg.shape
    i = np.floor((xyz[:, 0] - cfg.x[0]) / cfg.cell).astype(np.int64)
    j = np.floor((xyz[:, 1] - cfg.y[0]) / cfg.cell).astype(np.int64)
    inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny) & (xyz[:, 2] >= cfg.z[0]) & (xyz[:, 2] <= cfg.z[1])
    return i * ny + j, inside


def _occupancy_height(cell: np.ndarray, z: np.ndarray, cfg: BevConfig) -> tuple[np.ndarray, np.ndarray]:
    n = cfg.shape[0] * cfg.shape[1]
    count = np.bincount(cell, minlength=n)
    height = np.zeros(n, np.float64)
    np.maximum.at(height, cell, z - cfg.z[0])  # >= 0 inside the box, so an empty cell stays 0
    return count, height


def points_to_bev(xyz: np.ndarray, cfg: BevConfig, feats: np.ndarray | None = None) -> np.ndarray:
    """A point cloud already in the map frame, ``xyz [M, 3]`` (+ per-point ``feats [M, C]``), rasterised:
    ``[nx, ny, C + 2]`` (mean feats, occupancy, height). Non-finite points are dropped."""
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    keep = np.isfinite(xyz).all(1)
    cell, inside = cell_of(xyz, cfg)
    keep &= inside
    cell, z = cell[keep], xyz[keep, 2]
    count, height = _occupancy_height(cell, z, cfg)
    chans = []
    if feats is not None:
        feats = np.asarray(feats, np.float64).reshape(len(xyz), -1)[keep]
        sums = np.stack([np.bincount(cell, weights=feats[:, c], minlength=len(count)) for c in range(feats.shape[1])], 1)
        chans.append(sums / np.maximum(count, 1)[:, None])
    chans += [np.log1p(count)[:, None], height[:, None]]
    return np.concatenate(chans, 1).reshape(*cfg.shape, -1).astype(np.float32)


def lift_to_bev(depth_m: np.ndarray, K: np.ndarray, extrinsics: np.ndarray | None, cfg: BevConfig,
                grid: np.ndarray | None = None, rgb: np.ndarray | None = None) -> np.ndarray:
    """One depth frame lifted into the map (module docstring).

    depth_m ``[H, W]`` metres (0 / NaN = no return), K ``[3, 3]``, extrinsics ``[4, 4]`` camera -> map frame
    (None: the camera frame is the map frame), grid ``[g, g, D]`` (or ``[g*g, D]``) features of the image's
    patches, row-major over the image, rgb ``[H, W, 3]`` uint8 registered to the depth. Returns
    ``[nx, ny, D (+3) + 2]`` float32.
    """
    depth = np.asarray(depth_m, np.float32)
    depth = depth[..., 0] if depth.ndim == 3 and depth.shape[-1] == 1 else depth
    if depth.ndim != 2:
        raise DataError(f"bev: depth must be [H, W], got {tuple(np.shape(depth_m))}")
    h, w = depth.shape
    valid, xyz = pixel_points(depth, np.asarray(K, np.float64).reshape(3, 3), cfg.depth_min, cfg.depth_max)
    xyz = transform_points(xyz, extrinsics)
    cell, inside = cell_of(xyz, cfg)
    pix, cell, zmap = valid[inside], cell[inside], xyz[inside, 2]
    count, height = _occupancy_height(cell, zmap, cfg)
    n, denom = len(count), np.maximum(count, 1)[:, None]
    chans = []
    if grid is not None:
        grid = np.asarray(grid, np.float32)
        g = grid.shape[0] if grid.ndim == 3 else int(np.sqrt(grid.shape[0]) + 0.5)
        if (grid.ndim == 3 and grid.shape[1] != g) or (grid.ndim == 2 and g * g != grid.shape[0]) or grid.ndim not in (2, 3):
            raise DataError(f"bev: grid features must be [g, g, D] or [g*g, D], got {tuple(grid.shape)}")
        flat = grid.reshape(g * g, -1)
        patch = (pix // w * g // h) * g + (pix % w * g // w)  # the image patch each pixel falls in
        pairs = np.bincount(cell * (g * g) + patch, minlength=n * g * g).reshape(n, g * g)
        chans.append((pairs.astype(np.float32) @ flat) / denom)
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape[:2] != (h, w):
            raise DataError(f"bev: rgb {rgb.shape[1]}x{rgb.shape[0]} is not registered to depth {w}x{h}")
        col = rgb.reshape(-1, 3)[pix].astype(np.float64) / 255.0
        chans.append(np.stack([np.bincount(cell, weights=col[:, c], minlength=n) for c in range(3)], 1) / denom)
    chans += [np.log1p(count)[:, None], height[:, None]]
    return np.concatenate(chans, 1).reshape(*cfg.shape, -1).astype(np.float32)
