"""Piper forward and inverse kinematics from the SDK's DH table (hardware.md §2.5).

Modified (Craig) DH, firmware ≥ S-V1.6-3 (``dh_is_offset=1``): link i is
``RotX(alpha_{i-1}) · TransX(a_{i-1}) · RotZ(theta_i + offset_i) · TransZ(d_i)``; lengths in mm as in
``piper_sdk/kinematics/piper_fk.py`` and converted to metres here. At zero joints the flange sits at
(56.128, 0, 213.266) mm, which matches the SDK's ``init_pos`` (tested).

The tool centre point (TCP) is the centre of the two finger pads, ``TCP_OFFSET_M`` along the flange's
z axis (the URDF puts the gripper 0.135 m beyond link 6). TCP frame: z = approach direction (from the
flange towards the finger tips), y = the closing axis (the fingers move along ±y), x = y × z.

Inverse kinematics is numerical damped least squares with j4 held (the SO101 leader has no forearm
roll, hardware.md §2.8), which leaves exactly five joints for position + approach direction + the
yaw of the closing axis. It is used offline by the scripted operator, never in a control loop.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DH_A_M: tuple[float, ...] = (0.0, 0.0, 0.28503, -0.02198, 0.0, 0.0)
DH_ALPHA_RAD: tuple[float, ...] = (0.0, -math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2)
DH_D_M: tuple[float, ...] = (0.123, 0.0, 0.0, 0.25075, 0.0, 0.091)
DH_THETA_OFFSET_RAD: tuple[float, ...] = (0.0, -math.radians(172.22), -math.radians(102.78), 0.0, 0.0, 0.0)

TCP_OFFSET_M = 0.135
"""Flange → centre of the finger pads along the flange z axis."""

_CA = tuple(math.cos(a) for a in DH_ALPHA_RAD)
_ALPHA_KIND = tuple(0 if abs(a) < 1e-12 else (1 if a > 0 else -1) for a in DH_ALPHA_RAD)
_SA = tuple(math.sin(a) for a in DH_ALPHA_RAD)


@dataclass(frozen=True, slots=True)
class Pose:
    """Rigid pose: ``position_m`` (3,) and rotation ``rotation`` (3, 3) whose columns are the axes."""

    position_m: np.ndarray
    rotation: np.ndarray


def link_frames(joints_rad: Sequence[float], first: int = 0,
                before: np.ndarray | None = None) -> list[np.ndarray]:
    """Base-frame 4x4 transforms of links 1..6 (the last one is the flange).

    With ``first`` > 0, only those of links ``first + 1``..6, continuing from ``before`` (link
    ``first``'s transform for these joints, e.g. of a pose that differs from this one in later
    joints only): the same products, so the same bits as the full chain."""
    frames: list[np.ndarray] = []
    t = np.eye(4) if before is None else before
    for i in range(first, 6):
        th = joints_rad[i] + DH_THETA_OFFSET_RAD[i]
        ct, st = math.cos(th), math.sin(th)
        ca, sa, a, d = _CA[i], _SA[i], DH_A_M[i], DH_D_M[i]
        # One flat list reshaped: the same C-contiguous matrix as from nested rows, built in less
        # time (the operator's IK evaluates this a few thousand times an episode).
        link = np.array([ct, -st, 0.0, a, st * ca, ct * ca, -sa, -sa * d,
                         st * sa, ct * sa, ca, ca * d, 0.0, 0.0, 0.0, 1.0]).reshape(4, 4)
        t = t @ link
        frames.append(t)
    return frames


def tcp_fast(
    joints_rad: Sequence[float], origins: list[tuple[float, float, float]] | None = None
) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """TCP rotation (row-major 9-tuple) and position (m) with scalar math only.

    Same result as ``tcp_pose`` (tested) at a third of the cost: every Piper twist is 0 or ±π/2, so
    each link multiplies the rotation's columns by a sparse matrix. Used by the physics at 250 Hz.
    When ``origins`` is a list, the origins of links 1..6 are appended to it (for drawing).
    Written out link by link (the same operations in the same order as ``_tcp_with_origins``'s loop,
    so the same bits, tested; the loop's bookkeeping cost as much as its arithmetic).
    """
    if origins is not None:
        return _tcp_with_origins(joints_rad, origins)
    q0, q1, q2, q3, q4, q5 = joints_rad
    o0, o1, o2, o3, o4, o5 = DH_THETA_OFFSET_RAD
    a0, a1, a2, a3, a4, a5 = DH_A_M
    d0, d1, d2, d3, d4, d5 = DH_D_M
    cos, sin = math.cos, math.sin
    # Columns of the running rotation and the running position.
    c0x, c0y, c0z = 1.0, 0.0, 0.0
    c1x, c1y, c1z = 0.0, 1.0, 0.0
    c2x, c2y, c2z = 0.0, 0.0, 1.0
    px = py = pz = 0.0
    th = q0 + o0
    ct, st = cos(th), sin(th)
    px += a0 * c0x + d0 * c2x
    py += a0 * c0y + d0 * c2y
    pz += a0 * c0z + d0 * c2z
    c0x, c0y, c0z, c1x, c1y, c1z = (
        ct * c0x + st * c1x,
        ct * c0y + st * c1y,
        ct * c0z + st * c1z,
        ct * c1x - st * c0x,
        ct * c1y - st * c0y,
        ct * c1z - st * c0z,
    )
    th = q1 + o1
    ct, st = cos(th), sin(th)
    px += a1 * c0x + d1 * c1x
    py += a1 * c0y + d1 * c1y
    pz += a1 * c0z + d1 * c1z
    c0x, c0y, c0z, c1x, c1y, c1z, c2x, c2y, c2z = (
        ct * c0x - st * c2x,
        ct * c0y - st * c2y,
        ct * c0z - st * c2z,
        -st * c0x - ct * c2x,
        -st * c0y - ct * c2y,
        -st * c0z - ct * c2z,
        c1x,
        c1y,
        c1z,
    )
    th = q2 + o2
    ct, st = cos(th), sin(th)
    px += a2 * c0x + d2 * c2x
    py += a2 * c0y + d2 * c2y
    pz += a2 * c0z + d2 * c2z
    c0x, c0y, c0z, c1x, c1y, c1z = (
        ct * c0x + st * c1x,
        ct * c0y + st * c1y,
        ct * c0z + st * c1z,
        ct * c1x - st * c0x,
        ct * c1y - st * c0y,
        ct * c1z - st * c0z,
    )
    th = q3 + o3
    ct, st = cos(th), sin(th)
    px += a3 * c0x - d3 * c1x
    py += a3 * c0y - d3 * c1y
    pz += a3 * c0z - d3 * c1z
    c0x, c0y, c0z, c1x, c1y, c1z, c2x, c2y, c2z = (
        ct * c0x + st * c2x,
        ct * c0y + st * c2y,
        ct * c0z + st * c2z,
        ct * c2x - st * c0x,
        ct * c2y - st * c0y,
        ct * c2z - st * c0z,
        -c1x,
        -c1y,
        -c1z,
    )
    th = q4 + o4
    ct, st = cos(th), sin(th)
    px += a4 * c0x + d4 * c1x
    py += a4 * c0y + d4 * c1y
    pz += a4 * c0z + d4 * c1z
    c0x, c0y, c0z, c1x, c1y, c1z, c2x, c2y, c2z = (
        ct * c0x - st * c2x,
        ct * c0y - st * c2y,
        ct * c0z - st * c2z,
        -st * c0x - ct * c2x,
        -st * c0y - ct * c2y,
        -st * c0z - ct * c2z,
        c1x,
        c1y,
        c1z,
    )
    th = q5 + o5
    ct, st = cos(th), sin(th)
    px += a5 * c0x - d5 * c1x
    py += a5 * c0y - d5 * c1y
    pz += a5 * c0z - d5 * c1z
    c0x, c0y, c0z, c1x, c1y, c1z, c2x, c2y, c2z = (
        ct * c0x + st * c2x,
        ct * c0y + st * c2y,
        ct * c0z + st * c2z,
        ct * c2x - st * c0x,
        ct * c2y - st * c0y,
        ct * c2z - st * c0z,
        -c1x,
        -c1y,
        -c1z,
    )

    t = TCP_OFFSET_M
    rotation = (c0x, c1x, c2x, c0y, c1y, c2y, c0z, c1z, c2z)
    return rotation, (px + t * c2x, py + t * c2y, pz + t * c2z)


def _tcp_with_origins(
    joints_rad: Sequence[float], origins: list[tuple[float, float, float]]
) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """``tcp_fast`` appending the origins of links 1..6 to ``origins`` (one link per loop turn)."""
    # Columns of the running rotation and the running position.
    c0x, c0y, c0z = 1.0, 0.0, 0.0
    c1x, c1y, c1z = 0.0, 1.0, 0.0
    c2x, c2y, c2z = 0.0, 0.0, 1.0
    px = py = pz = 0.0
    for q, offset, a, d, kind in zip(
        joints_rad, DH_THETA_OFFSET_RAD, DH_A_M, DH_D_M, _ALPHA_KIND, strict=True
    ):
        th = q + offset
        ct, st = math.cos(th), math.sin(th)
        if kind == 0:
            px += a * c0x + d * c2x
            py += a * c0y + d * c2y
            pz += a * c0z + d * c2z
            c0x, c0y, c0z, c1x, c1y, c1z = (
                ct * c0x + st * c1x,
                ct * c0y + st * c1y,
                ct * c0z + st * c1z,
                ct * c1x - st * c0x,
                ct * c1y - st * c0y,
                ct * c1z - st * c0z,
            )
        elif kind < 0:  # alpha = -pi/2
            px += a * c0x + d * c1x
            py += a * c0y + d * c1y
            pz += a * c0z + d * c1z
            c0x, c0y, c0z, c1x, c1y, c1z, c2x, c2y, c2z = (
                ct * c0x - st * c2x,
                ct * c0y - st * c2y,
                ct * c0z - st * c2z,
                -st * c0x - ct * c2x,
                -st * c0y - ct * c2y,
                -st * c0z - ct * c2z,
                c1x,
                c1y,
                c1z,
            )
        else:  # alpha = +pi/2
            px += a * c0x - d * c1x
            py += a * c0y - d * c1y
            pz += a * c0z - d * c1z
            c0x, c0y, c0z, c1x, c1y, c1z, c2x, c2y, c2z = (
                ct * c0x + st * c2x,
                ct * c0y + st * c2y,
                ct * c0z + st * c2z,
                ct * c2x - st * c0x,
                ct * c2y - st * c0y,
                ct * c2z - st * c0z,
                -c1x,
                -c1y,
                -c1z,
            )
        origins.append((px, py, pz))
    t = TCP_OFFSET_M
    rotation = (c0x, c1x, c2x, c0y, c1y, c2y, c0z, c1z, c2z)
    return rotation, (px + t * c2x, py + t * c2y, pz + t * c2z)


def tcp_pose(joints_rad: Sequence[float]) -> Pose:
    """Pose of the pad centre (TCP) for joints j1..j6 (rad)."""
    return _tcp_of_flange(link_frames(joints_rad)[-1])


def _tcp_of_flange(flange: np.ndarray) -> Pose:
    rotation = flange[:3, :3]
    position = flange[:3, 3] + rotation[:, 2] * TCP_OFFSET_M
    return Pose(position, rotation.copy())


def joint_positions(joints_rad: Sequence[float]) -> np.ndarray:
    """(8, 3) points for drawing the arm: base, link origins 1..6 and the TCP (m)."""
    origins: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
    _, tcp = tcp_fast(joints_rad, origins)
    origins.append(tcp)
    return np.array(origins)


def top_down_rotation(yaw_rad: float) -> np.ndarray:
    """TCP rotation pointing straight down (z = -Z) with the closing axis at ``yaw_rad`` in the table
    plane (y = (cos yaw, sin yaw, 0))."""
    y_axis = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    z_axis = np.array([0.0, 0.0, -1.0])
    x_axis = np.cross(y_axis, z_axis)
    return np.column_stack([x_axis, y_axis, z_axis])


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle vector rotating ``current`` onto ``target`` (base frame)."""
    r = target @ current.T
    cos_angle = max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))
    angle = math.acos(cos_angle)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = math.sin(angle)
    if s < 1e-9:
        return 0.5 * axis
    return axis * (angle / (2.0 * s))


class IKError(ValueError):
    """No joint solution within limits reaches the requested pose."""


_IK_JOINTS = (0, 1, 2, 4, 5)  # j4 is held


def solve_ik(
    position_m: Sequence[float],
    rotation: np.ndarray,
    seed_rad: Sequence[float],
    lower_rad: Sequence[float],
    upper_rad: Sequence[float],
    *,
    tolerance_m: float = 1e-4,
    tolerance_rad: float = 1e-3,
    max_iterations: int = 200,
) -> tuple[float, ...]:
    """Joints j1..j6 placing the TCP at ``position_m`` with ``rotation``; j4 stays at ``seed_rad[3]``.

    Damped least squares on the 6-D pose error with a finite-difference Jacobian over the five free
    joints; iterates are kept inside the joint limits. Raises ``IKError`` when it does not converge.
    """
    q = np.array(seed_rad, dtype=float)
    target_p = np.asarray(position_m, dtype=float)
    lower, upper = np.asarray(lower_rad, dtype=float), np.asarray(upper_rad, dtype=float)
    q = np.clip(q, lower, upper)
    damping = 1e-3
    orientation_weight = 0.1  # metres per radian: balances mm-level position and mrad-level angle
    err_norm = math.inf
    for _ in range(max_iterations):
        frames = link_frames(q)
        pose = _tcp_of_flange(frames[-1])
        e_p = target_p - pose.position_m
        e_r = _rotation_error(rotation, pose.rotation)
        if float(np.linalg.norm(e_p)) < tolerance_m and float(np.linalg.norm(e_r)) < tolerance_rad:
            return tuple(float(v) for v in q)
        err = np.concatenate([e_p, orientation_weight * e_r])
        err_norm = float(np.linalg.norm(err))
        jac = np.zeros((6, len(_IK_JOINTS)))
        h = 1e-6
        for col, j in enumerate(_IK_JOINTS):
            dq = q.copy()
            dq[j] += h
            # Links before j are those of q: continue from q's chain (the same bits as from the base).
            p2 = _tcp_of_flange(link_frames(dq, j, frames[j - 1] if j > 0 else None)[-1])
            jac[:3, col] = (p2.position_m - pose.position_m) / h
            jac[3:, col] = orientation_weight * _rotation_error(p2.rotation, pose.rotation) / h
        jjt = jac @ jac.T + (damping**2) * np.eye(6)
        step = jac.T @ np.linalg.solve(jjt, err)
        for col, j in enumerate(_IK_JOINTS):
            q[j] += step[col]
        q = np.clip(q, lower, upper)
    raise IKError(
        f"IK did not converge to {tuple(round(float(v), 4) for v in target_p)} m (residual {err_norm:.3g})"
    )
