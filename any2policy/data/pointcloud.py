"""Point clouds for the policy: depth + intrinsics (or a native cloud) -> a fixed-size ``[N, C]`` set.

One path serves the converter (recorded depth or PointCloud2), the feature cache and the simulator at
evaluation time, so a policy never sees a differently-made cloud at test time:

    depth [H, W] m --unproject (K; numpy or Open3D)--> xyz [M, 3] (+ rgb [M, 3])
        --extrinsics (camera -> world, optional)--> --workspace crop--> --voxel grid mean-->
        --farthest-point sampling (fpsample QuickFPS) to exactly N--> points [N, C], mask [N]

``points[:, :3]`` is xyz in metres (camera frame, or world frame when extrinsics are given),
``points[:, 3:6]`` is rgb in 0..1 when the cloud has colour (C = 6); a cloud without colour (a lidar
scan, depth with no registered RGB) has C = 3, not three constant columns. When fewer than N points survive the
crop, the rest are zero rows with ``mask`` False (the encoders ignore them).

Farthest-point sampling uses `fpsample` (QuickFPS, ~20 ms for 4096 of 18k points); Open3D's
tensor-API FPS takes seconds per frame and is deliberately not used. Images are assumed rectified
(distortion ``D`` is not applied), which is what ROS ``image_rect`` / simulator renders give.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from any2policy.common.errors import ConfigError, DataError

METHODS = ("numpy", "open3d")
_CELL_OFFSET = 1 << 20  # voxel keys cover +-2**20 cells per axis


@dataclass
class PointCloudConfig:
    """How a depth frame or raw cloud becomes the fixed-size policy input."""

    num_points: int = 1024                                 # N: points per frame after sampling (paper: 1024)
    crop_min: tuple[float, float, float] | None = None     # workspace box lower corner (m), None = no crop
    crop_max: tuple[float, float, float] | None = None     # workspace box upper corner (m), None = no crop
    voxel_size: float = 0.005                              # voxel edge (m) for the grid mean; 0 = off
    depth_min: float = 0.05                                # depth (m) below which a pixel is no return
    depth_max: float = 5.0                                 # depth (m) beyond which a pixel is ignored
    seed: int = 0                                          # picks the FPS start point: same seed, same cloud
    method: str = "numpy"                                  # unprojection backend: "numpy" | "open3d"
    fps_bucket_height: int = 5                             # QuickFPS KD-tree height (bucket 2**h points)

    def __post_init__(self) -> None:
        if self.num_points < 1:
            raise ConfigError(f"pointcloud.num_points must be >= 1, got {self.num_points}")
        if self.method not in METHODS:
            raise ConfigError(f"pointcloud.method must be one of {METHODS}, got {self.method!r}")
        if (self.crop_min is None) != (self.crop_max is None):
            raise ConfigError("pointcloud.crop needs both min and max (or neither)")
        if self.crop_min is not None:
            lo, hi = np.asarray(self.crop_min, float), np.asarray(self.crop_max, float)
            if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
                raise ConfigError(f"pointcloud.crop min {list(self.crop_min)} must be below max "
                                  f"{list(self.crop_max)} on x, y and z")
        if self.voxel_size < 0:
            raise ConfigError(f"pointcloud.voxel_size must be >= 0, got {self.voxel_size}")
        if not 0 <= self.depth_min < self.depth_max:
            raise ConfigError(f"pointcloud.depth_min {self.depth_min} must be in [0, depth_max {self.depth_max})")


# ------------------------------------------------------------------------------------------------
# unprojection

@functools.lru_cache(maxsize=8)
def _pixel_rays(h: int, w: int, fx: float, fy: float, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ``(u - cx) / fx`` and ``(v - cy) / fy``, each ``[H * W]`` float32 (cached per camera)."""
    u = (np.arange(w, dtype=np.float32) - cx) / fx
    v = (np.arange(h, dtype=np.float32) - cy) / fy
    return np.tile(u, h), np.repeat(v, w)


def _check_inputs(depth_m: np.ndarray, K: np.ndarray, rgb: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    depth = np.asarray(depth_m)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise DataError(f"depth must be [H, W] metres, got shape {tuple(depth.shape)}")
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"camera intrinsics K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if rgb is not None and np.asarray(rgb).shape != (*depth.shape, 3):
        raise DataError(f"rgb shape {tuple(np.shape(rgb))} does not match depth {tuple(depth.shape)} (need [H, W, 3])")
    return depth.astype(np.float32, copy=False), K


def pixel_points(depth: np.ndarray, K: np.ndarray, depth_min: float, depth_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The valid pixels of a depth frame ``[H, W]`` (flat indices ``[M]``, depth in (depth_min, depth_max]) and
    their camera-frame points ``[M, 3]`` float32 (the numpy unprojection; the bird's-eye map uses it too)."""
    h, w = depth.shape
    ru, rv = _pixel_rays(h, w, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    z = depth.reshape(-1)
    # NaN compares False, so NaN/0/out-of-range pixels all drop here.
    valid = np.flatnonzero((z > depth_min) & (z <= depth_max))
    # np.take and writes into one [M, 3] buffer: ~2x faster than boolean/fancy indexing + np.stack
    zv = np.take(z, valid)
    xyz = np.empty((len(valid), 3), np.float32)
    np.multiply(np.take(ru, valid), zv, out=xyz[:, 0])
    np.multiply(np.take(rv, valid), zv, out=xyz[:, 1])
    xyz[:, 2] = zv
    return valid, xyz


def _unproject_numpy(depth: np.ndarray, K: np.ndarray, rgb: np.ndarray | None, cfg: PointCloudConfig):
    valid, xyz = pixel_points(depth, K, cfg.depth_min, cfg.depth_max)
    col = None if rgb is None else np.take(np.asarray(rgb, dtype=np.uint8).reshape(-1, 3), valid, axis=0)
    return xyz, col


def _unproject_open3d(depth: np.ndarray, K: np.ndarray, rgb: np.ndarray | None, cfg: PointCloudConfig):
    import open3d as o3d

    h, w = depth.shape
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    # Open3D treats NaN as a valid depth; zero it (0 = no return there as well).
    d = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    d[d <= cfg.depth_min] = 0
    d_img = o3d.geometry.Image(np.ascontiguousarray(d))
    if rgb is None:
        pcd = o3d.geometry.PointCloud.create_from_depth_image(
            d_img, intr, depth_scale=1.0, depth_trunc=cfg.depth_max, project_valid_depth_only=True)
        col = None
    else:
        # Without convert_rgb_to_intensity=False Open3D silently turns the colours to grey.
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb, dtype=np.uint8)), d_img, depth_scale=1.0,
            depth_trunc=cfg.depth_max, convert_rgb_to_intensity=False)
        pcd = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr)
        col = np.round(np.asarray(pcd.colors) * 255.0).astype(np.uint8)
    return np.asarray(pcd.points, dtype=np.float32), col


# ------------------------------------------------------------------------------------------------
# crop -> voxel -> FPS (shared by depth and native clouds)

def voxel_downsample(xyz: np.ndarray, rgb: np.ndarray | None, voxel_size: float):
    """Mean of the points (and colours) in each occupied voxel, like Open3D's ``voxel_down_sample``.

    xyz ``[M, 3]`` float32, rgb ``[M, 3]`` uint8 or None -> ``[V, 3]`` float32, ``[V, 3]`` uint8 | None,
    voxels in ascending key order (deterministic).
    """
    if voxel_size <= 0 or len(xyz) == 0:
        return xyz, rgb
    # Pack the three cell indices into one int64 (21 bits each, +-2**20 cells = +-5 km at 5 mm):
    # no per-cloud min/max pass, which costs more than the sort on [M, 3] strided columns.
    cell = np.floor(xyz * np.float32(1.0 / voxel_size)).astype(np.int64)
    np.clip(cell, -_CELL_OFFSET, _CELL_OFFSET - 1, out=cell)
    cell += _CELL_OFFSET
    key = (cell[:, 0] << 42) | (cell[:, 1] << 21) | cell[:, 2]
    # Stable sort: points of one voxel stay in input order, so the float sums are reproducible.
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    new_voxel = np.empty(len(key_sorted), dtype=bool)
    new_voxel[0] = True
    np.not_equal(key_sorted[1:], key_sorted[:-1], out=new_voxel[1:])
    starts = np.flatnonzero(new_voxel)
    count = np.diff(np.append(starts, len(key_sorted))).astype(np.float32)[:, None]
    # One segmented sum over contiguous runs (reduceat) is ~6x faster than a bincount per column;
    # float32 is exact enough for means of a few hundred points.
    out_xyz = np.add.reduceat(np.take(xyz, order, axis=0), starts, axis=0) / count
    out_rgb = None
    if rgb is not None:
        # Integer sums are exact (and skip a float copy of [M, 3]); as float32 they equal the float32
        # sums of the same uint8 values while below 2**24, i.e. for any voxel of < 65793 points.
        sums = np.add.reduceat(np.take(rgb, order, axis=0), starts, axis=0, dtype=np.uint32)
        out_rgb = np.clip(np.round(sums.astype(np.float32) / count), 0, 255).astype(np.uint8)
    return out_xyz, out_rgb


def farthest_point_indices(xyz: np.ndarray, n: int, seed: int = 0, bucket_height: int = 5) -> np.ndarray:
    """Indices ``[<= min(n, M)]`` of a farthest-point sample of ``xyz [M, 3]``, in FPS order, each at
    most once; the start point comes from `seed`."""
    m = len(xyz)
    if m <= n:
        return np.arange(m)
    import fpsample

    start = int(np.random.default_rng(seed).integers(m))
    # QuickFPS needs 2**h <= M: small clouds (a tight crop) get a shallower KD-tree
    h = max(1, min(bucket_height, int(np.log2(m))))
    idx = fpsample.bucket_fps_kdline_sampling(np.ascontiguousarray(xyz, dtype=np.float32), n,
                                              h=h, start_idx=start)
    idx = np.asarray(idx, dtype=np.int64)
    # With fewer distinct points than n (duplicates, voxel grid off) QuickFPS repeats an index;
    # keep each point once so the mask counts real points and the rest becomes padding.
    _, first = np.unique(idx, return_index=True)
    return idx if len(first) == len(idx) else idx[np.sort(first)]


def transform_points(xyz: np.ndarray, extrinsics: np.ndarray | None) -> np.ndarray:
    """``xyz [M, 3]`` moved by a 4x4 camera -> world (or map) matrix, in float64, returned as float32."""
    if extrinsics is None:
        return xyz
    T = np.asarray(extrinsics, dtype=np.float64)
    if T.shape != (4, 4):
        raise DataError(f"extrinsics must be a 4x4 camera->world matrix, got shape {T.shape}")
    return (xyz.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def _inside(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``lo <= xyz <= hi`` on all three axes, per point: the same comparisons as
    ``np.all((xyz >= lo) & (xyz <= hi), axis=1)``, combined per column in place (~4x faster: numpy's
    ``all`` over a 3-wide axis is slow)."""
    inside = np.greater_equal(xyz[:, 0], lo[0])
    inside &= xyz[:, 0] <= hi[0]
    for a in (1, 2):
        inside &= xyz[:, a] >= lo[a]
        inside &= xyz[:, a] <= hi[a]
    return inside


def process_points(xyz: np.ndarray, rgb: np.ndarray | None, cfg: PointCloudConfig,
                   extrinsics: np.ndarray | None = None, *, finite: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Crop, voxel-downsample and farthest-point-sample a cloud to exactly ``cfg.num_points``.

    xyz ``[M, 3]`` metres (non-finite rows are dropped), rgb ``[M, 3]`` uint8 or None, extrinsics
    optional 4x4 camera->world applied before the crop; `finite` = the caller guarantees finite xyz
    (unprojected depth), which skips that check. Returns points ``[N, 6]`` float32 (xyz, rgb/255), or
    ``[N, 3]`` (xyz) when `rgb` is None, and mask ``[N]`` bool (False = zero padding).
    """
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != xyz.shape:
            raise DataError(f"point colours shape {tuple(rgb.shape)} does not match xyz {tuple(xyz.shape)}")
        rgb = rgb.astype(np.uint8, copy=False)
    if not finite:
        ok = np.isfinite(xyz).all(axis=1)
        if not ok.all():
            xyz, rgb = xyz[ok], None if rgb is None else rgb[ok]
    xyz = transform_points(xyz, extrinsics)
    if cfg.crop_min is not None:
        inside = _inside(xyz, np.asarray(cfg.crop_min, np.float32), np.asarray(cfg.crop_max, np.float32))
        xyz, rgb = xyz[inside], None if rgb is None else rgb[inside]
    xyz, rgb = voxel_downsample(xyz, rgb, cfg.voxel_size)
    idx = farthest_point_indices(xyz, cfg.num_points, cfg.seed, cfg.fps_bucket_height)

    n = cfg.num_points
    # Colour channels only when the cloud has colour: constant zero columns would be padding a dataset
    # health check flags, and a model would spend weights on them.
    points = np.zeros((n, 3 if rgb is None else 6), dtype=np.float32)
    mask = np.zeros(n, dtype=bool)
    k = len(idx)
    points[:k, :3] = xyz[idx]
    if rgb is not None:
        points[:k, 3:] = rgb[idx].astype(np.float32) / 255.0
    mask[:k] = True
    return points, mask


def depth_to_points(depth_m: np.ndarray, K: np.ndarray, rgb: np.ndarray | None = None,
                    cfg: PointCloudConfig | None = None,
                    extrinsics: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A depth frame -> the fixed-size cloud.

    depth_m ``[H, W]`` (or ``[H, W, 1]``) float32 metres, 0/NaN = no return; K ``[3, 3]`` pinhole
    intrinsics of the (rectified) depth image; rgb ``[H, W, 3]`` uint8 registered to the depth, or None;
    extrinsics optional 4x4 camera->world. Returns points ``[N, 6]`` float32 (``[N, 3]`` without rgb) and
    mask ``[N]`` bool.
    """
    cfg = cfg or PointCloudConfig()
    depth, K = _check_inputs(depth_m, K, rgb)
    unproject = _unproject_open3d if cfg.method == "open3d" else _unproject_numpy
    xyz, col = unproject(depth, K, rgb, cfg)
    # numpy unprojection keeps finite depths in (depth_min, depth_max] only; Open3D's output is checked
    return process_points(xyz, col, cfg, extrinsics, finite=cfg.method == "numpy")


def unproject(depth_m: np.ndarray, K: np.ndarray, rgb: np.ndarray | None = None,
              cfg: PointCloudConfig | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Only the unprojection step: every valid pixel as xyz ``[M, 3]`` float32 (+ rgb ``[M, 3]`` uint8)."""
    cfg = cfg or PointCloudConfig()
    depth, K = _check_inputs(depth_m, K, rgb)
    return (_unproject_open3d if cfg.method == "open3d" else _unproject_numpy)(depth, K, rgb, cfg)
