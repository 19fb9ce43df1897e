"""Orientation from three SMRs: the frame their triangle spans, and its derivative.

The frame of points p1, p2, p3: origin p1, x along p2 - p1, z normal to the triangle,
y = z × x (docs/design.md: "R built from the three SMRs"). Orientation errors compare the frame of the
measured points with the frame of the model's points, both ways the paper uses: ISO 9283 Euler
angle deviations (its eq. 4) and the log-map angle |log(R_m^T R_c)| (its eq. 5).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def triangle_frames(points: np.ndarray) -> np.ndarray:
    """Rotation (N, 3, 3), columns x y z, of the frames of triangles ``points`` (N, 3, 3)."""
    u = points[:, 1] - points[:, 0]
    v = points[:, 2] - points[:, 0]
    x = u / np.linalg.norm(u, axis=1, keepdims=True)
    n = np.cross(u, v)
    z = n / np.linalg.norm(n, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def frame_rotation_jacobian(points: np.ndarray) -> np.ndarray:
    """d omega / d points (N, 3, 9): the small world-frame rotation omega of the triangle frame
    (R <- Exp(omega) R) per displacement of the nine point coordinates (p1, p2, p3)."""
    u = points[:, 1] - points[:, 0]
    v = points[:, 2] - points[:, 0]
    R = triangle_frames(points)
    x, y, z = R[:, :, 0], R[:, :, 1], R[:, :, 2]
    nu = np.linalg.norm(u, axis=1)[:, None]
    nn = np.linalg.norm(np.cross(u, v), axis=1)[:, None]
    # omega.z = y.du/|u|;  omega.y = -z.du/|u|;  omega.x = -y.dn/|n|, dn = du x v + u x dv
    #   y.(du x v) = du.(v x y),  y.(u x dv) = dv.(y x u)
    d_wz_du = y / nu
    d_wy_du = -z / nu
    d_wx_du = -np.cross(v, y) / nn
    d_wx_dv = -np.cross(y, u) / nn
    # components in the frame basis -> world: omega = x wx + y wy + z wz
    N = points.shape[0]
    d_du = np.einsum("ni,nj->nij", x, d_wx_du) + np.einsum("ni,nj->nij", y, d_wy_du) \
        + np.einsum("ni,nj->nij", z, d_wz_du)
    d_dv = np.einsum("ni,nj->nij", x, d_wx_dv)
    out = np.zeros((N, 3, 9))
    out[:, :, 3:6] = d_du            # u = p2 - p1
    out[:, :, 6:9] = d_dv            # v = p3 - p1
    out[:, :, 0:3] = -d_du - d_dv
    return out


def log_angle(R_measured: np.ndarray, R_model: np.ndarray) -> np.ndarray:
    """|log(R_m^T R_c)| per pose (N,) in rad — the paper's eq. (5)."""
    rel = np.einsum("nji,njk->nik", R_measured, R_model)
    return np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1)


def log_vector(R_measured: np.ndarray, R_model: np.ndarray) -> np.ndarray:
    """log(R_m^T R_c) as rotation vectors (N, 3), in the measured frame."""
    rel = np.einsum("nji,njk->nik", R_measured, R_model)
    return Rotation.from_matrix(rel).as_rotvec()


def euler_deviation(R_measured: np.ndarray, R_model: np.ndarray) -> np.ndarray:
    """ISO 9283 orientation deviation (N, 3): |a_m - a_c|, |b_m - b_c|, |c_m - c_c| in rad, with
    a b c the rotations about the fixed x, y, z axes; differences wrapped to (-pi, pi]."""
    e_m = Rotation.from_matrix(R_measured).as_euler("xyz")
    e_c = Rotation.from_matrix(R_model).as_euler("xyz")
    return np.abs((e_m - e_c + np.pi) % (2 * np.pi) - np.pi)
