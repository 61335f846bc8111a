"""BEV ground-displacement maps in metres for the monitor's Rerun view (the paper's Figure 6).

Conventions are the project's (README, "Conventions"; ``reco.geometry``): ego frame x forward, y left,
z up, ground z = 0; extrinsics ego -> camera; offsets ``[roll, pitch, yaw, tx, ty, tz]`` move the camera about
its own optical centre. Here offsets come in DISPLAY units (degrees / metres), as the replay holds them.

The ground-displacement field for a cell centre ``X``, with the pose that took the image ``T_a`` and the
pose that reads it ``T_b``: project ``X`` through ``K @ T_a`` to pixel ``p``, intersect the ray of ``p``
under ``T_b`` with z = 0 to get ``X'``, report ``|X'_xy - X_xy|`` (NaN where the cell is behind the camera,
outside the image or the ray misses the ground). The maps:

* ``noisy``        = field(T_true, T_nominal)        -- what an uncompensated detector suffers
* ``compensation`` = field(T_compensated, T_nominal) -- what the model's correction moves
* ``residual``     = field(T_true, T_compensated)    -- what is left after compensation

``T_compensated`` is region-blended, as in the model's compensated BEV sampler: region ``j``'s
corrected extrinsic is ``T_j = apply_offset(T_nominal, offset_j)`` and the cell's gate weights ``w_j(r)``
(``r = hypot(x, y)``, the cell's ground range) blend them:

* forward map (``compensation``): the blended pixel ``p = sum_j w_j project(X, T_j)`` (exactly the
  model's sampling position), back-projected under ``T_nominal``;
* inverse map (``residual``): the ray of ``p = project(X, T_true)`` back-projected under every ``T_j``
  and the ground points blended, ``X' = sum_j w_j X'_j`` (exact wherever one region has all the weight,
  a first-order approximation of the inverse of the blend inside the soft transition band).

Regions: region 0 uses the ``near`` offset and every other region the ``far`` offset (the replay keeps
only ``offsets[0]`` and ``offsets[-1]``); pass ``region_offsets`` (k, 6) to give every region its own.
Variants: ``soft`` (``soft_gate`` with ``tau_m``), ``hard`` (``hard_gate``), ``global`` (one offset
everywhere: the far one; a global model has a single region, so near == far there) and ``none``
(zero offset: the compensation map is all zeros where defined, residual == noisy).

Components whose weight is below ``_MIN_WEIGHT`` are ignored (a soft gate is never exactly 0), so a far
region's offset that looks above the horizon does not blank the near field.

Everything is vectorised numpy (float64) over the grid; the default grid costs about a millisecond.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from reco import geometry, geometry_np

__all__ = ["DisplacementGrid", "VARIANTS", "displacement_maps", "gate_profile"]

VARIANTS: tuple[str, ...] = ("soft", "hard", "global", "none")
_MIN_WEIGHT = 1e-6


@dataclass
class DisplacementGrid:
    """A BEV grid of cell centres (metres, ego frame). Maps are (H, W) = (len(xs), len(ys)): row i is
    ``x = xs[i]`` (forward), column j is ``y = ys[j]`` (left), as in ``reco.geometry.ground_displacement``."""

    x_range_m: tuple[float, float] = (0.0, 140.0)
    y_range_m: tuple[float, float] = (-51.2, 51.2)
    cell_m: float = 1.0
    xs: np.ndarray = field(init=False, repr=False)
    ys: np.ndarray = field(init=False, repr=False)
    range_m: np.ndarray = field(init=False, repr=False)  # (H, W) ground range of every cell centre

    def __post_init__(self) -> None:
        self.x_range_m = (float(self.x_range_m[0]), float(self.x_range_m[1]))
        self.y_range_m = (float(self.y_range_m[0]), float(self.y_range_m[1]))
        self.cell_m = float(self.cell_m)
        xs, ys = geometry.bev_cell_centers(self.x_range_m, self.y_range_m, self.cell_m, dtype=torch.float64)
        self.xs, self.ys = xs.numpy(), ys.numpy()
        self.range_m = np.hypot(self.xs[:, None], self.ys[None, :])
        self._gx = np.repeat(self.xs, len(self.ys))  # (N,) flattened row-major like the maps
        self._gy = np.tile(self.ys, len(self.xs))
        self._ground = np.stack([self._gx, self._gy, np.zeros_like(self._gx)], axis=1)  # (N, 3) ego, z = 0

    @property
    def shape(self) -> tuple[int, int]:
        return (len(self.xs), len(self.ys))


# ----------------------------------------------------------------------------- gates


def _check_variant(variant: str) -> None:
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


def gate_profile(boundaries_m, tau_m: float, variant: str, ranges_m) -> np.ndarray:
    """Region weights over ground range.

    Args:
        boundaries_m: (k-1,) range boundaries, metres (increasing).
        tau_m: soft-gate temperature, metres (used by ``soft`` only).
        variant: ``soft`` | ``hard`` | ``global`` | ``none``.
        ranges_m: (R,) or any shape of ground ranges, metres.

    Returns:
        (R, k) float64 weights summing to 1 per range (k = len(boundaries_m) + 1). ``global`` and ``none`` apply a
        single offset everywhere: all the weight sits in the last (far) region.
    """
    _check_variant(variant)
    b = np.asarray(boundaries_m, dtype=np.float64).reshape(-1)
    r = np.asarray(ranges_m, dtype=np.float64)
    k = b.size + 1
    if variant in ("global", "none") or k == 1:
        w = np.zeros((*r.shape, k))
        w[..., -1] = 1.0
        return w
    rt, bt = torch.from_numpy(r), torch.from_numpy(b)
    if variant == "hard":
        return geometry.hard_gate(rt, bt).numpy()
    return geometry.soft_gate(rt, bt, float(tau_m)).numpy()


# ----------------------------------------------------------------------------- geometry (numpy, vectorised)


def _as6(name: str, value) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.shape != (6,):
        raise ValueError(f"{name} must have 6 values [roll, pitch, yaw (deg), tx, ty, tz (m)], got shape {a.shape}")
    return a


def _corrected_extrinsics(T_nominal: np.ndarray, offsets_display: np.ndarray) -> np.ndarray:
    """(n, 4, 4) ``apply_offset(T_nominal, offset)`` for display-unit offsets (n, 6)."""
    return geometry_np.apply_offset(T_nominal, geometry_np.offset_from_display(offsets_display))


def _project(grid: DisplacementGrid, K: np.ndarray, T: np.ndarray, image_size) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, N, 2) and validity (n, N) of the grid's ground points under extrinsics T (n, 4, 4)."""
    pix, _, valid = geometry_np.project(grid._ground, K, T)
    return pix, valid & _inside(pix, image_size)


def _inside(pix: np.ndarray, image_size) -> np.ndarray:
    if image_size is None:
        return np.ones(pix.shape[:-1], dtype=bool)
    w, h = image_size
    u, v = pix[..., 0], pix[..., 1]
    return (u >= 0) & (u < w) & (v >= 0) & (v < h)


def _backproject(pix: np.ndarray, K_inv: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground points xy (n, N, 2) and hits (n, N) of pixels (N, 2) or (n, N, 2) under extrinsics T (n, 4, 4)."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    center = -np.einsum("nji,nj->ni", R, t)  # (n, 3) = -R^T t
    rays_cam = pix[..., 0:1] * K_inv[:, 0] + pix[..., 1:2] * K_inv[:, 1] + K_inv[:, 2]  # (.., N, 3) = K^-1 [u v 1]
    rays_ego = rays_cam @ R  # R^T r per row; (N, 3) @ (n, 3, 3) broadcasts to (n, N, 3)
    dz = rays_ego[..., 2]
    hit = dz < -1e-9
    scale = -center[:, None, 2] / np.where(hit, dz, -1.0)
    hit &= scale > 0
    xy = center[:, None, :2] + scale[..., None] * rays_ego[..., :2]
    return xy, hit


def _blend(values: np.ndarray, valid: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blend (k, N, 2) values by weights (k, N); valid where every component with weight counts is valid."""
    used = w > _MIN_WEIGHT
    ok = np.all(valid | ~used, axis=0)
    wu = np.where(used, w, 0.0)
    total = wu.sum(0)
    out = (np.where(valid, 1.0, 0.0)[..., None] * values * wu[..., None]).sum(0) / np.where(total > 0, total, 1.0)[:, None]
    return out, ok


def _field(grid: DisplacementGrid, xy: np.ndarray, ok: np.ndarray) -> np.ndarray:
    d = np.hypot(xy[:, 0] - grid._gx, xy[:, 1] - grid._gy)
    d = np.where(ok, d, np.nan)
    return d.reshape(grid.shape).astype(np.float32)


def displacement_maps(
    K,
    T_nominal,
    image_size: tuple[int, int] | None,
    near,
    far,
    boundaries_m,
    tau_m: float,
    variant: str,
    offset_true=None,
    grid: DisplacementGrid | None = None,
    *,
    region_offsets=None,
) -> dict[str, np.ndarray]:
    """Ground-displacement maps (metres) of one frame's compensation.

    Args:
        K: (3, 3) intrinsics. T_nominal: (4, 4) nominal ego -> camera extrinsic.
        image_size: ``(width, height)`` pixels; cells whose pixel falls outside are NaN (None: no image bound).
        near, far: (6,) the model's near / far offsets, DISPLAY units (degrees, metres).
        boundaries_m: (k-1,) range boundaries, metres.
        tau_m: soft-gate temperature, metres.
        variant: ``soft`` | ``hard`` | ``global`` | ``none``.
        offset_true: (6,) true offset (display units) or None (a log without ground truth).
        grid: the BEV grid (default :class:`DisplacementGrid`).
        region_offsets: optional (k, 6) display-unit offsets, one per region (overrides near/far for the regions).

    Returns:
        ``{"compensation": (H, W)}`` plus ``"noisy"`` and ``"residual"`` when ``offset_true`` is given; float32
        metres, NaN where undefined.
    """
    _check_variant(variant)
    grid = grid if grid is not None else DisplacementGrid()
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    T_nominal = np.asarray(T_nominal, dtype=np.float64).reshape(4, 4)
    K_inv = np.linalg.inv(K)
    b = np.asarray(boundaries_m, dtype=np.float64).reshape(-1)
    k = b.size + 1

    if variant == "none":
        offsets = np.zeros((1, 6))
    elif variant == "global":
        offsets = _as6("far", far)[None]
    elif region_offsets is not None:
        offsets = np.asarray(region_offsets, dtype=np.float64).reshape(-1, 6)
        if len(offsets) != k:
            raise ValueError(f"region_offsets needs {k} rows for {k - 1} boundaries, got {len(offsets)}")
    else:
        offsets = np.concatenate([_as6("near", near)[None], np.repeat(_as6("far", far)[None], k - 1, axis=0)])

    n = len(offsets)
    if n == 1:
        w = np.ones((1, grid._gx.size))
    else:
        w = gate_profile(b, tau_m, variant, grid.range_m.reshape(-1)).T  # (k, N)

    rows = [offsets]
    if offset_true is not None:
        rows.append(_as6("offset_true", offset_true)[None])
    poses = _corrected_extrinsics(T_nominal, np.concatenate(rows))  # (n [+1], 4, 4)
    T_regions = poses[:n]
    T_nom = T_nominal[None]

    # compensation = field(T_comp, T_nominal): blend the regions' pixels, read them under the nominal pose.
    pix_r, vis_r = _project(grid, K, T_regions, None)
    pix_c, ok_c = _blend(pix_r, vis_r, w)
    ok_c &= _inside(pix_c, image_size)
    xy_c, hit_c = _backproject(pix_c[None], K_inv, T_nom)
    out = {"compensation": _field(grid, xy_c[0], ok_c & hit_c[0])}

    if offset_true is not None:
        T_true = poses[n:]
        pix_t, vis_t = _project(grid, K, T_true, image_size)  # (1, N, 2)
        # noisy = field(T_true, T_nominal)
        xy_n, hit_n = _backproject(pix_t, K_inv, T_nom)
        out["noisy"] = _field(grid, xy_n[0], vis_t[0] & hit_n[0])
        # residual = field(T_true, T_comp): read the true pixel under every region's pose, blend the ground points.
        xy_r, hit_r = _backproject(pix_t[0], K_inv, T_regions)  # (n, N, 2)
        xy_b, ok_b = _blend(xy_r, hit_r, w)
        out["residual"] = _field(grid, xy_b, ok_b & vis_t[0])
    return out
