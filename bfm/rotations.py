"""Batched rotation math in torch. Quaternions are (w, x, y, z), MuJoCo's order, over the last axis."""

from __future__ import annotations

import torch

Tensor = torch.Tensor


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quat_conj(q: Tensor) -> Tensor:
    return torch.cat((q[..., :1], -q[..., 1:]), dim=-1)


def quat_normalize(q: Tensor) -> Tensor:
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v by unit quaternions q (broadcasting over leading axes)."""
    w = q[..., :1]
    xyz = q[..., 1:]
    t = 2.0 * torch.cross(xyz.expand_as(v), v, dim=-1)
    return v + w * t + torch.cross(xyz.expand_as(v), t, dim=-1)


def quat_rotate_inverse(q: Tensor, v: Tensor) -> Tensor:
    return quat_rotate(quat_conj(q), v)


def yaw_quat(q: Tensor) -> Tensor:
    """The heading (rotation about world z) part of q."""
    w, x, y, z = q.unbind(-1)
    yaw = torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return quat_from_yaw(yaw)


def quat_from_yaw(yaw: Tensor) -> Tensor:
    half = 0.5 * yaw
    zeros = torch.zeros_like(half)
    return torch.stack((torch.cos(half), zeros, zeros, torch.sin(half)), dim=-1)


def quat_to_rpy(q: Tensor) -> Tensor:
    """Roll, pitch, yaw (extrinsic x-y-z, i.e. R = Rz(yaw) Ry(pitch) Rx(roll))."""
    w, x, y, z = q.unbind(-1)
    roll = torch.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = torch.asin((2.0 * (w * y - z * x)).clamp(-1.0, 1.0))
    yaw = torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return torch.stack((roll, pitch, yaw), dim=-1)


def quat_from_rpy(rpy: Tensor) -> Tensor:
    roll, pitch, yaw = rpy.unbind(-1)
    cr, sr = torch.cos(roll * 0.5), torch.sin(roll * 0.5)
    cp, sp = torch.cos(pitch * 0.5), torch.sin(pitch * 0.5)
    cy, sy = torch.cos(yaw * 0.5), torch.sin(yaw * 0.5)
    return torch.stack(
        (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ),
        dim=-1,
    )


def quat_to_axis_angle(q: Tensor) -> Tensor:
    """Rotation vector (axis * angle), angle in [0, pi]."""
    q = torch.where(q[..., :1] < 0, -q, q)
    xyz = q[..., 1:]
    sin_half = xyz.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, q[..., :1])
    scale = torch.where(sin_half > 1e-8, angle / sin_half.clamp_min(1e-12), torch.full_like(angle, 2.0))
    return xyz * scale


def quat_angle(q: Tensor) -> Tensor:
    """Rotation angle of q in [0, pi]."""
    w = q[..., 0].abs().clamp(max=1.0)
    return 2.0 * torch.acos(w)


def quat_diff_angle(a: Tensor, b: Tensor) -> Tensor:
    """Angle of the rotation between a and b."""
    return quat_angle(quat_mul(quat_conj(a), b))


def quat_to_tan_norm(q: Tensor) -> Tensor:
    """6D rotation feature: the rotated x (tangent) and z (normal) axes, continuous unlike quaternions."""
    shape = q.shape[:-1] + (3,)
    ex = torch.zeros(shape, dtype=q.dtype, device=q.device)
    ex[..., 0] = 1.0
    ez = torch.zeros_like(ex)
    ez[..., 2] = 1.0
    return torch.cat((quat_rotate(q, ex), quat_rotate(q, ez)), dim=-1)


def quat_slerp(a: Tensor, b: Tensor, t: Tensor) -> Tensor:
    """Spherical interpolation; t broadcasts against a[..., :1]."""
    dot = (a * b).sum(-1, keepdim=True)
    b = torch.where(dot < 0, -b, b)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    near = sin_theta < 1e-6
    safe = torch.where(near, torch.ones_like(sin_theta), sin_theta)
    wa = torch.where(near, 1.0 - t, torch.sin((1.0 - t) * theta) / safe)
    wb = torch.where(near, t, torch.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)


def projected_gravity(q: Tensor) -> Tensor:
    """World gravity direction (0, 0, -1) in the body frame of q."""
    g = torch.zeros(q.shape[:-1] + (3,), dtype=q.dtype, device=q.device)
    g[..., 2] = -1.0
    return quat_rotate_inverse(q, g)


def angular_velocity_from_quats(q0: Tensor, q1: Tensor, dt: float) -> Tensor:
    """World-frame angular velocity taking q0 to q1 in dt seconds."""
    return quat_to_axis_angle(quat_mul(q1, quat_conj(q0))) / dt


def yaw_cross(yaw_rate: Tensor, v: Tensor) -> Tensor:
    """w_z z x v for yaw rates (..., 1) and vectors (..., 3): how fast a vector fixed in the world moves in a frame
    turning about the vertical at w_z is minus this."""
    x, y = v[..., 0:1], v[..., 1:2]
    return torch.cat((-yaw_rate * y, yaw_rate * x, torch.zeros_like(x)), -1)


def wrap_angle(a: Tensor) -> Tensor:
    return torch.remainder(a + torch.pi, 2.0 * torch.pi) - torch.pi


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) of unit quaternions."""
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return torch.stack(
        (
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ),
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def yaw_matrix(q: Tensor) -> Tensor:
    """Heading rotation matrices (..., 3, 3) of quaternions."""
    w, x, y, z = q.unbind(-1)
    yaw = torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack((c, -s, zero, s, c, zero, zero, zero, one), dim=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_tan_norm(m: Tensor) -> Tensor:
    """6D feature (x axis, z axis) of rotation matrices (..., 3, 3); equals quat_to_tan_norm."""
    return torch.cat((m[..., :, 0], m[..., :, 2]), dim=-1)
