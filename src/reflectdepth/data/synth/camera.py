"""The synthetic camera: intrinsics, orientation, primary rays and the mirrored (virtual) view.

Frames. Scenes are built in the *heading frame*: origin at the camera centre, x right, y down,
z forward along the horizontal viewing direction (the camera's yaw), so the water is the plane
``y = h`` (``h`` = camera height above the water). The camera frame is OpenCV's (x right,
y down, z forward). Camera -> heading: ``X_h = R_hc X_c`` with ``R_hc = Rx(pitch) Rz(roll)``:
roll turns the camera about its optical axis (positive lowers the camera's right side, so the
horizon rises towards the right of the image), then pitch tilts the optical axis, positive =
looking up, **negative = looking down**. Yaw (the heading of the camera in a world frame, x east,
z north) only sets where the sun and the wind come from. Hence (DESIGN.md §2) the water plane
in camera coordinates is ``n = R_hcᵀ (0, 1, 0)`` (world "down" seen from the camera), ``d = h``.

The virtual camera (the real one mirrored across the water, DESIGN.md §2) sees the scene point
``X`` at pixel ``(u, 2·cy - v)`` of the flipped image when the real camera sees its mirror image
at ``(u, v)``; :meth:`Camera.virtual_bboxes` uses this to cull reflection rays per object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """``K`` (3, 3) float64 for a horizontal field of view: square pixels,
    ``fx = fy = (W/2)/tan(hfov/2)``, principal point ``((W-1)/2, (H-1)/2)``."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def rotation_heading_from_camera(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """``R_hc`` (3, 3): camera-frame vectors to heading-frame vectors (see module doc)."""
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    # With y down, this rotation about x lifts the optical axis (0, 0, 1) to (0, -sin p, cos p).
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), -np.sin(p)], [0.0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0.0], [np.sin(r), np.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return rx @ rz


def mirror_pose_np(normal: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """DESIGN.md §2 mirror pose ``T_virtual_real`` in NumPy: ``R = F(I - 2nnᵀ)``,
    ``t = 2dFn``, ``F = diag(1, -1, 1)``."""
    flip = np.diag([1.0, -1.0, 1.0])
    R = flip @ (np.eye(3) - 2.0 * np.outer(normal, normal))
    return R, 2.0 * distance * flip @ normal


@dataclass(frozen=True)
class Camera:
    """A pinhole camera ``height`` metres above the water, looking along the heading frame's z.

    Attributes:
        K: (3, 3) float64 intrinsics, pixels.
        R_hc: (3, 3) float64 camera -> heading rotation.
        height_m: camera height above the water (= plane distance ``d``).
        width, height: image size in pixels.
    """

    K: np.ndarray
    R_hc: np.ndarray
    height_m: float
    width: int
    height: int

    @property
    def normal(self) -> np.ndarray:
        """Water-plane normal in camera coordinates (3,), camera -> water."""
        return self.R_hc.T @ np.array([0.0, 1.0, 0.0])

    def pixel_rays(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions in the heading frame ``(3, N)`` float32 for pixels ``(u, v)``
        (any shape, flattened) and their camera-frame z component ``(N,)`` (z-depth = ray
        length · that component)."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        x = (np.asarray(u, np.float32).ravel() - np.float32(cx)) * np.float32(1 / fx)
        y = (np.asarray(v, np.float32).ravel() - np.float32(cy)) * np.float32(1 / fy)
        inv_len = 1.0 / np.sqrt(x * x + y * y + 1.0)
        R = self.R_hc.astype(np.float32)
        dirs = np.stack([R[i, 0] * x + R[i, 1] * y + R[i, 2] for i in range(3)]) * inv_len
        return dirs, inv_len

    def grid_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pixel_rays` for every pixel, row-major ``(3, H·W)``, ``(H·W,)``."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        return self.pixel_rays(u, v)

    def _bboxes(self, centres_c: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Conservative pixel bounding boxes ``(M, 4)`` = (u0, u1, v0, v1) of spheres given in
        the frame of the camera whose image is being culled; spheres reaching behind it get
        the whole image (plus margin)."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        x, y, z = centres_c
        r = radii
        near = z - r
        ok = near > 0.05
        zn = np.where(ok, near, 1.0)
        zf = z + r
        ux = np.stack([(x - r) / zn, (x - r) / zf, (x + r) / zn, (x + r) / zf])
        vy = np.stack([(y - r) / zn, (y - r) / zf, (y + r) / zn, (y + r) / zf])
        box = np.stack(
            [fx * ux.min(0) + cx, fx * ux.max(0) + cx, fy * vy.min(0) + cy, fy * vy.max(0) + cy],
            1,
        )
        full = np.array([-1e4, 1e4, -1e4, 1e4])
        box[~ok] = full
        return box

    def bboxes(self, centres_h: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Pixel boxes ``(M, 4)`` (u0, u1, v0, v1) of heading-frame spheres ``(3, M)``, ``(M,)``."""
        return self._bboxes(self.R_hc.T @ centres_h, radii)

    def virtual_bboxes(self, centres_h: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Boxes ``(M, 4)`` of the spheres in the virtual camera's (flipped) image, whose pixel
        ``(u, v')`` is the reflection seen at real pixel ``(u, 2·cy - v')``."""
        R, t = mirror_pose_np(self.normal, self.height_m)
        return self._bboxes(R @ (self.R_hc.T @ centres_h) + t[:, None], radii)

    def virtual_depth(self, points_h: np.ndarray) -> np.ndarray:
        """Z-depth ``(N,)`` float32 of heading-frame points ``(3, N)`` in the virtual camera."""
        R, t = mirror_pose_np(self.normal, self.height_m)
        return (R[2] @ (self.R_hc.T @ points_h.astype(np.float64)) + t[2]).astype(np.float32)

    def virtual_pixels(self, points_h: np.ndarray) -> np.ndarray:
        """Flipped-image pixel coordinates ``(2, N)`` of heading-frame points ``(3, N)`` seen by
        the virtual camera (NaN behind it)."""
        R, t = mirror_pose_np(self.normal, self.height_m)
        pv = R @ (self.R_hc.T @ points_h.astype(np.float64)) + t[:, None]
        z = np.where(pv[2] > 1e-6, pv[2], np.nan)
        return np.stack(
            [self.K[0, 0] * pv[0] / z + self.K[0, 2], self.K[1, 1] * pv[1] / z + self.K[1, 2]]
        )
