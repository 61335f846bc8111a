"""Shared camera geometry: offsets, projection, ground displacement and range gates.

Every function here follows the project's conventions (README, "Conventions"):

* ego frame: ground-aligned, origin on the ground below the camera's nominal optical centre,
  x forward, y left, z up; the ground is z = 0.
* camera frame: OpenCV (x right, y down, z along the optical axis).
* extrinsic ``T`` (4x4): ego -> camera, ``X_cam = T @ X_ego``; camera pose ``C = inv(T)``.
* offset ``d = [roll, pitch, yaw, tx, ty, tz]`` (radians, metres): a rigid motion of the camera about
  its own optical centre, axes and translation in the ego frame::

      R_d = Rz(yaw) @ Ry(pitch) @ Rx(roll)
      C'  = [[R_d @ C[:3, :3], c + t], [0, 0, 0, 1]]      T' = inv(C')

  yaw > 0 turns the camera left, pitch > 0 tilts it down, tz > 0 raises it.

All functions are torch, batched over leading dimensions, differentiable, and work in float32 and
float64. Library functions take radians and metres; conversion to degrees happens at the edges.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

__all__ = [
    "AXES",
    "AXIS_UNITS",
    "ROTATION_AXES",
    "offset_to_rotation",
    "rotation_to_euler",
    "apply_offset",
    "relative_offset",
    "remove_offset",
    "invert_extrinsic",
    "camera_center",
    "project",
    "backproject_to_ground",
    "ground_displacement",
    "ground_displacement_vectors",
    "bev_cell_centers",
    "bev_range",
    "soft_gate",
    "hard_gate",
    "nominal_extrinsic",
    "camera_height_and_depression",
    "offset_to_display",
    "offset_from_display",
    "rotation_to_quaternion",
    "quaternion_to_rotation",
]

#: Offset component names in storage order.
AXES: tuple[str, ...] = ("roll", "pitch", "yaw", "tx", "ty", "tz")
ROTATION_AXES: tuple[str, ...] = AXES[:3]
#: The unit a user reads each axis in (library functions use radians for the rotations).
AXIS_UNITS: dict[str, str] = {"roll": "deg", "pitch": "deg", "yaw": "deg", "tx": "m", "ty": "m", "tz": "m"}

_EPS = 1e-9


# ----------------------------------------------------------------------------- checks


def _check_last_dims(name: str, tensor: torch.Tensor, dims: Sequence[int]) -> None:
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    tail = tuple(tensor.shape[-len(dims):]) if tensor.dim() >= len(dims) else tuple(tensor.shape)
    if tensor.dim() < len(dims) or tail != tuple(dims):
        want = "(..., " + ", ".join(str(d) for d in dims) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(tensor.shape)}")
    if not tensor.is_floating_point():
        raise TypeError(f"{name} must be a floating point tensor, got {tensor.dtype}")


# ----------------------------------------------------------------------------- rotations


def _axis_rotation(angle: torch.Tensor, axis: int) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) about ego axis 0 (x), 1 (y) or 2 (z) by ``angle`` (...) radians."""
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = [one, zero, zero, zero, c, -s, zero, s, c]
    elif axis == 1:
        rows = [c, zero, s, zero, one, zero, -s, zero, c]
    else:
        rows = [c, -s, zero, s, c, zero, zero, zero, one]
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


def offset_to_rotation(offset: torch.Tensor) -> torch.Tensor:
    """Rotation part of an offset.

    Args:
        offset: (..., 6) ``[roll, pitch, yaw, tx, ty, tz]`` in radians / metres (only the first three are used).

    Returns:
        (..., 3, 3) ``R_d = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, acting on ego-frame vectors.
    """
    _check_last_dims("offset", offset, (6,))
    roll, pitch, yaw = offset[..., 0], offset[..., 1], offset[..., 2]
    return _axis_rotation(yaw, 2) @ _axis_rotation(pitch, 1) @ _axis_rotation(roll, 0)


def rotation_to_euler(rotation: torch.Tensor) -> torch.Tensor:
    """Inverse of the rotation part of :func:`offset_to_rotation`.

    Args:
        rotation: (..., 3, 3) rotation matrices ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

    Returns:
        (..., 3) ``[roll, pitch, yaw]`` in radians, pitch in [-pi/2, pi/2].
    """
    _check_last_dims("rotation", rotation, (3, 3))
    r = rotation
    yaw = torch.atan2(r[..., 1, 0], r[..., 0, 0])
    pitch = torch.atan2(-r[..., 2, 0], torch.sqrt(r[..., 0, 0] ** 2 + r[..., 1, 0] ** 2 + _EPS**2))
    roll = torch.atan2(r[..., 2, 1], r[..., 2, 2])
    return torch.stack([roll, pitch, yaw], dim=-1)


# ----------------------------------------------------------------------------- extrinsics


def invert_extrinsic(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4) using the rotation transpose (exact, cheap)."""
    _check_last_dims("T", T, (4, 4))
    rot = T[..., :3, :3]
    trans = T[..., :3, 3:]
    rot_inv = rot.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = rot_inv
    out[..., :3, 3:] = -rot_inv @ trans
    out[..., 3, 3] = 1.0
    return out


def camera_center(T: torch.Tensor) -> torch.Tensor:
    """Optical centre in the ego frame (..., 3) of ego->camera extrinsics (..., 4, 4), metres."""
    _check_last_dims("T", T, (4, 4))
    return -(T[..., :3, :3].transpose(-1, -2) @ T[..., :3, 3:]).squeeze(-1)


def _compose_pose(rotation_cam_to_ego: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """Ego->camera extrinsic (..., 4, 4) from the camera's orientation (..., 3, 3) and centre (..., 3)."""
    rot_ego_to_cam = rotation_cam_to_ego.transpose(-1, -2)
    shape = rotation_cam_to_ego.shape[:-2]
    T = torch.zeros(*shape, 4, 4, dtype=rotation_cam_to_ego.dtype, device=rotation_cam_to_ego.device)
    T = T.clone()
    T[..., :3, :3] = rot_ego_to_cam
    T[..., :3, 3] = -(rot_ego_to_cam @ center.unsqueeze(-1)).squeeze(-1)
    T[..., 3, 3] = 1.0
    return T


def apply_offset(T: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Move ego->camera extrinsics by an offset (the camera's motion away from ``T``).

    Args:
        T: (..., 4, 4) ego->camera extrinsics.
        offset: (..., 6) ``[roll, pitch, yaw, tx, ty, tz]`` radians / metres, broadcastable against ``T``.

    Returns:
        (..., 4, 4) ``T' = inv(C')`` with ``C' = [[R_d @ C_R, c + t], [0, 1]]``.
    """
    _check_last_dims("T", T, (4, 4))
    _check_last_dims("offset", offset, (6,))
    rot_cam_to_ego = T[..., :3, :3].transpose(-1, -2)
    center = camera_center(T)
    r_d = offset_to_rotation(offset)
    return _compose_pose(r_d @ rot_cam_to_ego, center + offset[..., 3:])


def remove_offset(T_moved: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Undo :func:`apply_offset`: the extrinsic ``T`` with ``apply_offset(T, offset) == T_moved``.

    A calibration error of ``offset`` hands a model ``remove_offset(T_true, offset)`` for an image taken at
    ``T_true``; the model should then predict ``offset``.

    Args:
        T_moved: (..., 4, 4) ego->camera extrinsics.
        offset: (..., 6) radians / metres, broadcastable against ``T_moved``.
    """
    _check_last_dims("T_moved", T_moved, (4, 4))
    _check_last_dims("offset", offset, (6,))
    rot_cam_to_ego = T_moved[..., :3, :3].transpose(-1, -2)
    r_d = offset_to_rotation(offset)
    return _compose_pose(r_d.transpose(-1, -2) @ rot_cam_to_ego, camera_center(T_moved) - offset[..., 3:])


def relative_offset(T_from: torch.Tensor, T_to: torch.Tensor) -> torch.Tensor:
    """The offset that moves ``T_from`` to ``T_to``: ``apply_offset(T_from, relative_offset(T_from, T_to)) == T_to``.

    Args:
        T_from: (..., 4, 4) ego->camera extrinsics.
        T_to: (..., 4, 4) ego->camera extrinsics, broadcastable against ``T_from``.

    Returns:
        (..., 6) ``[roll, pitch, yaw, tx, ty, tz]`` radians / metres.
    """
    _check_last_dims("T_from", T_from, (4, 4))
    _check_last_dims("T_to", T_to, (4, 4))
    rot_from = T_from[..., :3, :3].transpose(-1, -2)
    rot_to = T_to[..., :3, :3].transpose(-1, -2)
    r_d = rot_to @ rot_from.transpose(-1, -2)
    translation = camera_center(T_to) - camera_center(T_from)
    return torch.cat([rotation_to_euler(r_d), translation], dim=-1)


def nominal_extrinsic(
    height_m: float | torch.Tensor,
    depression_rad: float | torch.Tensor,
    yaw_rad: float | torch.Tensor = 0.0,
    roll_rad: float | torch.Tensor = 0.0,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Ego->camera extrinsic of a pole camera ``height_m`` above the ego origin.

    The reference is a level camera looking along ego +x; the pose is that reference moved by the
    offset ``[roll, depression, yaw, 0, 0, height]`` (so depression > 0 looks down at the road).

    Returns:
        (..., 4, 4) with ``...`` the broadcast shape of the arguments.
    """
    args = [torch.as_tensor(a, dtype=dtype) for a in (roll_rad, depression_rad, yaw_rad, height_m)]
    roll, pitch, yaw, height = torch.broadcast_tensors(*args)
    zero = torch.zeros_like(roll)
    level_cam_to_ego = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=dtype)
    level = _compose_pose(level_cam_to_ego.expand(*roll.shape, 3, 3), torch.zeros(*roll.shape, 3, dtype=dtype))
    return apply_offset(level, torch.stack([roll, pitch, yaw, zero, zero, height], dim=-1))


def camera_height_and_depression(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Height of the optical centre above the ground (m) and the optical axis' angle below the horizon (rad)."""
    _check_last_dims("T", T, (4, 4))
    height = camera_center(T)[..., 2]
    optical_axis_ego = T[..., 2, :3]  # third row of R = camera z axis expressed in ego
    depression = torch.asin((-optical_axis_ego[..., 2]).clamp(-1.0, 1.0))
    return height, depression


# ----------------------------------------------------------------------------- projection


def project(points_ego: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection of ego-frame points.

    Args:
        points_ego: (..., N, 3) points in the ego frame, metres.
        K: (..., 3, 3) intrinsics, pixels.
        T: (..., 4, 4) ego->camera extrinsics.

    Returns:
        pixels (..., N, 2) ``(u, v)`` and depth (..., N) along the optical axis, metres.
        Pixels of points at or behind the camera (depth <= 0) are not meaningful: mask them by depth.
    """
    _check_last_dims("points_ego", points_ego, (3,))
    _check_last_dims("K", K, (3, 3))
    _check_last_dims("T", T, (4, 4))
    cam = points_ego @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
    depth = cam[..., 2]
    safe = torch.where(depth.abs() < 1e-6, torch.full_like(depth, 1e-6), depth)
    uvw = cam @ K.transpose(-1, -2)
    pixels = uvw[..., :2] / safe.unsqueeze(-1)
    return pixels, depth


def backproject_to_ground(pixels: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Intersect the rays of pixels with the ground plane z = 0.

    Args:
        pixels: (..., N, 2) pixel coordinates.
        K: (..., 3, 3) intrinsics.
        T: (..., 4, 4) ego->camera extrinsics.

    Returns:
        ground points (..., N, 3) in the ego frame (z = 0) and a validity mask (..., N): the ray points
        down and meets the ground in front of the camera.
    """
    _check_last_dims("pixels", pixels, (2,))
    _check_last_dims("K", K, (3, 3))
    _check_last_dims("T", T, (4, 4))
    homog = torch.cat([pixels, torch.ones_like(pixels[..., :1])], dim=-1)
    rays_cam = homog @ torch.linalg.inv(K).transpose(-1, -2)
    rays_ego = rays_cam @ T[..., :3, :3]  # R^T applied to row vectors
    center = camera_center(T).unsqueeze(-2)
    dz = rays_ego[..., 2]
    valid = dz < -1e-9
    safe_dz = torch.where(valid, dz, -torch.ones_like(dz))
    scale = -center[..., 2] / safe_dz
    valid = valid & (scale > 0)
    points = center + scale.unsqueeze(-1) * rays_ego
    points = torch.cat([points[..., :2], torch.zeros_like(points[..., 2:])], dim=-1)
    return points, valid


def bev_cell_centers(
    x_range_m: tuple[float, float], y_range_m: tuple[float, float], cell_m: float, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell centres of a BEV grid: xs (H,) along ego x and ys (W,) along ego y, metres."""
    if cell_m <= 0:
        raise ValueError(f"cell_m must be positive, got {cell_m}")
    (x0, x1), (y0, y1) = x_range_m, y_range_m
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"empty BEV range x={x_range_m} y={y_range_m}")
    nx, ny = int(round((x1 - x0) / cell_m)), int(round((y1 - y0) / cell_m))
    xs = x0 + (torch.arange(nx, dtype=dtype) + 0.5) * cell_m
    ys = y0 + (torch.arange(ny, dtype=dtype) + 0.5) * cell_m
    return xs, ys


def bev_range(xs: torch.Tensor, ys: torch.Tensor) -> torch.Tensor:
    """Ground range ``r = sqrt(x^2 + y^2)`` (H, W) of the grid of cell centres xs (H,) by ys (W,)."""
    return torch.sqrt(xs[:, None] ** 2 + ys[None, :] ** 2)


def ground_displacement_vectors(
    K: torch.Tensor,
    T_a: torch.Tensor,
    T_b: torch.Tensor,
    xs: torch.Tensor,
    ys: torch.Tensor,
    image_size: tuple[int, int] | None = None,
) -> torch.Tensor:
    """Signed ground displacement in metres between the pose that took an image and the pose that reads it.

    For each ground cell centre ``X = (xs[i], ys[j], 0)``: project through ``K @ T_a`` to pixel ``p``,
    intersect the ray of ``p`` under ``T_b`` with z = 0 to get ``X'``, and report ``X'_xy - X_xy`` (ego x, y).
    :func:`ground_displacement` is its length.

    Args:
        K: (..., 3, 3) intrinsics.
        T_a: (..., 4, 4) pose that took the image (ego->camera).
        T_b: (..., 4, 4) pose used to interpret it.
        xs: (H,) cell centres along ego x, metres.  ys: (W,) along ego y.
        image_size: optional ``(width, height)`` in pixels; cells that fall outside the image are NaN.

    Returns:
        (..., H, W, 2) metres, NaN where the cell is behind the camera, outside the image, or its ray misses the
        ground.
    """
    _check_last_dims("K", K, (3, 3))
    _check_last_dims("T_a", T_a, (4, 4))
    _check_last_dims("T_b", T_b, (4, 4))
    if xs.dim() != 1 or ys.dim() != 1:
        raise ValueError(f"xs and ys must be 1-D, got {tuple(xs.shape)} and {tuple(ys.shape)}")
    dtype = torch.promote_types(K.dtype, T_a.dtype)
    gx, gy = torch.meshgrid(xs.to(dtype), ys.to(dtype), indexing="ij")
    grid = torch.stack([gx, gy, torch.zeros_like(gx)], dim=-1).reshape(-1, 3)
    pixels, depth = project(grid, K.to(dtype), T_a.to(dtype))
    ground, hits = backproject_to_ground(pixels, K.to(dtype), T_b.to(dtype))
    valid = hits & (depth > 0)
    if image_size is not None:
        width, height = image_size
        u, v = pixels[..., 0], pixels[..., 1]
        valid = valid & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    disp = ground[..., :2] - grid[..., :2]
    disp = torch.where(valid[..., None], disp, torch.full_like(disp, float("nan")))
    return disp.reshape(*disp.shape[:-2], xs.shape[0], ys.shape[0], 2)


def ground_displacement(
    K: torch.Tensor,
    T_a: torch.Tensor,
    T_b: torch.Tensor,
    xs: torch.Tensor,
    ys: torch.Tensor,
    image_size: tuple[int, int] | None = None,
) -> torch.Tensor:
    """Ground displacement field in metres between the pose that took an image and the pose that reads it.

    For each ground cell centre ``X = (xs[i], ys[j], 0)``: project through ``K @ T_a`` to pixel ``p``,
    intersect the ray of ``p`` under ``T_b`` with z = 0 to get ``X'``, and report ``|X'_xy - X_xy|``: the length
    of :func:`ground_displacement_vectors`, which takes the same arguments.

    Returns:
        (..., H, W) metres, NaN where the cell is behind the camera, outside the image, or its ray misses the ground.
    """
    vectors = ground_displacement_vectors(K, T_a, T_b, xs, ys, image_size)
    valid = torch.isfinite(vectors).all(dim=-1)
    # the length of the finite vectors only: a NaN cell must not give NaN gradients to the others
    safe = torch.where(valid[..., None], vectors, torch.zeros_like(vectors))
    disp = torch.linalg.vector_norm(safe, dim=-1)
    return torch.where(valid, disp, torch.full_like(disp, float("nan")))


# ----------------------------------------------------------------------------- range gates


def _gate_inputs(range_m: torch.Tensor, boundaries_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if boundaries_m.dim() < 1:
        raise ValueError("boundaries_m must have shape (..., k-1)")
    lead = boundaries_m.shape[:-1]
    if tuple(range_m.shape[: len(lead)]) != tuple(lead):
        raise ValueError(
            f"range_m {tuple(range_m.shape)} must start with the leading dims of boundaries_m {tuple(boundaries_m.shape)}"
        )
    extra = range_m.dim() - len(lead)
    b = boundaries_m.reshape(*lead, *([1] * extra), boundaries_m.shape[-1])
    return range_m.unsqueeze(-1), b


def _partition(step: torch.Tensor) -> torch.Tensor:
    """Region weights (..., k) from the k-1 'beyond boundary i' indicators (..., k-1)."""
    ones = torch.ones_like(step[..., :1])
    zeros = torch.zeros_like(step[..., :1])
    upper = torch.cat([ones, step], dim=-1)  # beyond boundary i-1 (region 0 always)
    lower = torch.cat([step, zeros], dim=-1)  # beyond boundary i
    return upper - lower


def soft_gate(range_m: torch.Tensor, boundaries_m: torch.Tensor, tau_m: float) -> torch.Tensor:
    """Soft region weights over range: ``g_i = sigmoid((r - b_i) / tau)`` turned into a partition of unity.

    With k-1 boundaries (k regions) the weight of region j is ``g_j - g_{j+1}`` (``g_0 = 1``, ``g_k = 0``);
    for k = 2 this is ``[1 - g, g]``, the paper's near/far blend. Boundaries should be increasing.

    Args:
        range_m: (..., S...) ground range of each sample point, metres; its leading dims match ``boundaries_m``'s.
        boundaries_m: (..., k-1) range boundaries, metres.
        tau_m: temperature in metres (> 0).

    Returns:
        (..., S..., k) non-negative weights summing to 1.
    """
    if tau_m <= 0:
        raise ValueError(f"tau_m must be positive, got {tau_m}; use hard_gate for a step")
    r, b = _gate_inputs(range_m, boundaries_m)
    return _partition(torch.sigmoid((r - b) / tau_m))


def hard_gate(range_m: torch.Tensor, boundaries_m: torch.Tensor) -> torch.Tensor:
    """Hard region weights (one-hot) over range: region j where ``b_j <= r < b_{j+1}``. Same shapes as :func:`soft_gate`."""
    r, b = _gate_inputs(range_m, boundaries_m)
    return _partition((r >= b).to(range_m.dtype))


# ----------------------------------------------------------------------------- units and quaternions


def offset_to_display(offset: torch.Tensor) -> torch.Tensor:
    """(..., 6) radians/metres -> degrees/metres (what users read)."""
    _check_last_dims("offset", offset, (6,))
    scale = offset.new_tensor([180.0 / math.pi] * 3 + [1.0] * 3)
    return offset * scale


def offset_from_display(offset: torch.Tensor) -> torch.Tensor:
    """(..., 6) degrees/metres -> radians/metres (what the library takes)."""
    _check_last_dims("offset", offset, (6,))
    scale = offset.new_tensor([math.pi / 180.0] * 3 + [1.0] * 3)
    return offset * scale


def rotation_to_quaternion(rotation: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) as ``[x, y, z, w]`` with w >= 0."""
    _check_last_dims("rotation", rotation, (3, 3))
    r = rotation
    trace = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    # Pick, per matrix, the numerically largest of the four candidate components.
    candidates = torch.stack(
        [1 + trace, 1 + r[..., 0, 0] - r[..., 1, 1] - r[..., 2, 2], 1 - r[..., 0, 0] + r[..., 1, 1] - r[..., 2, 2],
         1 - r[..., 0, 0] - r[..., 1, 1] + r[..., 2, 2]],
        dim=-1,
    )
    best = candidates.argmax(dim=-1)
    s = torch.sqrt(candidates.gather(-1, best.unsqueeze(-1)).squeeze(-1).clamp(min=1e-12)) * 2
    qw = torch.stack([s / 4, (r[..., 2, 1] - r[..., 1, 2]) / s, (r[..., 0, 2] - r[..., 2, 0]) / s,
                      (r[..., 1, 0] - r[..., 0, 1]) / s], dim=-1)
    qx = torch.stack([(r[..., 2, 1] - r[..., 1, 2]) / s, s / 4, (r[..., 0, 1] + r[..., 1, 0]) / s,
                      (r[..., 0, 2] + r[..., 2, 0]) / s], dim=-1)
    qy = torch.stack([(r[..., 0, 2] - r[..., 2, 0]) / s, (r[..., 0, 1] + r[..., 1, 0]) / s, s / 4,
                      (r[..., 1, 2] + r[..., 2, 1]) / s], dim=-1)
    qz = torch.stack([(r[..., 1, 0] - r[..., 0, 1]) / s, (r[..., 0, 2] + r[..., 2, 0]) / s,
                      (r[..., 1, 2] + r[..., 2, 1]) / s, s / 4], dim=-1)
    table = torch.stack([qw, qx, qy, qz], dim=-2)  # (..., 4 cases, 4 [w, x, y, z])
    wxyz = table.gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    wxyz = torch.where(wxyz[..., :1] < 0, -wxyz, wxyz)
    wxyz = wxyz / torch.linalg.vector_norm(wxyz, dim=-1, keepdim=True)
    return torch.cat([wxyz[..., 1:], wxyz[..., :1]], dim=-1)


def quaternion_to_rotation(quaternion: torch.Tensor) -> torch.Tensor:
    """Quaternions (..., 4) ``[x, y, z, w]`` (normalised here) -> rotation matrices (..., 3, 3)."""
    _check_last_dims("quaternion", quaternion, (4,))
    norm = torch.linalg.vector_norm(quaternion, dim=-1, keepdim=True)
    if bool((norm < 1e-12).any()):
        raise ValueError("quaternion has zero norm (an unset rotation?)")
    x, y, z, w = (quaternion / norm).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*quaternion.shape[:-1], 3, 3)
