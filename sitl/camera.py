"""RGB-D camera renderer: ground by homography of its texture, boxes / walls face by face, the ground robot drawn in.

Entry point::

    cam = Camera(CameraSpec(), world, objects=[robot], rng=np.random.default_rng(0), errors=None)
    rgb, depth_mm = cam.render(p_w_m, R_w_c, t_s)   # uint8 (H, W, 3) R,G,B order; uint16 (H, W) mm
    rgb, z_m = cam.render_clean(p_w_m, R_w_c, t_s)  # noise-free; float32 true depth in m, inf = nothing
    uv_px, z_m = cam.project(points_w_m, p_w_m, R_w_c)
    t_deliver = cam.capture(p_w_m, R_w_c, t_s)      # render now, queue for delivery after the latency
    for f in cam.delivered(t_now_s): f.t_capture_s, f.t_delivery_s, f.rgb, f.depth_mm

Pose: ``p_w_m`` is the camera's optical centre in world ENU (m), ``R_w_c`` maps paper-camera-frame
vectors into the world (camera frame C: optical axis +x, y left, z up; at zero gimbal angles it
equals body FLU). The OpenCV frame (x right, y down, z forward) is used only inside this module.
The renderer reads the true pose; what it returns is what a real RGB-D camera gives (no pose).

Image: pinhole, no distortion, pixel centres at integer coordinates (cx = 319.5 is the centre of a
640 px row). Ground = ``world.texture`` warped by ``cv2.warpPerspective`` of the plane's homography
(one call per band of rows, each from the texture pyramid level with 1-2 texels per pixel so that
far ground is not aliased; a ground without texture is filled, not warped); beyond the world's
extent the ground is white (grey ``world.WHITE``). Boxes and walls (``world.faces``): each
front-facing quad, clipped to the near plane, is warped from its texture by its exact plane
homography into its bounding box, with its depth in closed form per pixel (1/z is affine in the
pixel for a plane) and composited by a per-pixel depth test (z-buffer), so the depth image holds the
nearest surface's exact depth and the RGB its texture. Where nothing is hit, a uniform sky colour
with invalid depth. Objects: boxes with Lambert-shaded coloured sides and a white top face carrying
the ArUco tag (the white margin is its quiet zone), drawn face by face with back-face culling,
near-plane clipping and an exact per-pixel ray-face test with the same depth test, so walls and
boxes hide the object behind them and the object hides what is behind it.

Depth: distance along the optical axis (OpenCV z), in millimetres; 0 = invalid (sky, or outside
``[depth_min_m, depth_max_m]`` after the error).

Errors (``errors``, a :class:`sitl.camera_errors.CameraErrors`; default ``CameraErrors.legacy(spec)``,
the model before the lab scenarios), all drawn from the ``rng`` passed in:

- depth: ``z (1 + bias_per_m) + (std0 + std_per_m z + std_per_m2 z^2) n`` per pixel, then whole mm;
  legacy: ``std(z) = depth_noise_std0_m + depth_noise_std_per_m * z`` (1.5 mm + 1.2 mm/m), no bias;
- blur (optics, before the sensor noise): Gaussian defocus, and motion blur from the camera's
  angular rate over the exposure (``render(..., omega_c_rad_s=w)``, rad/s in frame C; without it
  the rate is estimated from the previous render's pose if that is at most 0.2 s old);
- pixel noise: additive Gaussian ``pixel_noise_std_dn`` per channel, saturated to 0..255;
- latency: ``capture`` / ``delivered`` (``render`` returns the frame at once).

For speed (target >= 200 frames/s at 640x480), per-frame noise is taken from banks of Gaussian
samples drawn once from ``rng`` at construction, at a random offset drawn from ``rng`` per frame;
each pixel's noise is an N(0, std^2) sample, neighbouring pixels are independent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .camera_errors import CameraErrors, DeliveredFrame, FrameDelay, apply_blur, so3_log
from .objects import GroundRobot
from .world import LIGHT_W, WHITE, World

#: columns: OpenCV camera axes (x right, y down, z forward) expressed in the paper camera frame C
R_C_CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
SKY_RGB = (190, 210, 235)
_NEAR_M = 0.02
_LIGHT_W = LIGHT_W
_OMEGA_MAX_GAP_S = 0.2  # s: estimate the angular rate from the previous render only if it is this recent
_TOP_PX_PER_M = 1200.0  # top-face texture resolution (0.2 m tag -> 240 px, 40 px per cell)


@dataclass(frozen=True)
class CameraSpec:
    """Intrinsics (px), valid depth range (m), rate (Hz) and noise of the simulated RGB-D camera."""

    width_px: int = 640
    height_px: int = 480
    fx_px: float = 457.0
    fy_px: float = 457.0
    cx_px: float = 319.5
    cy_px: float = 239.5
    depth_min_m: float = 0.25
    depth_max_m: float = 9.0
    rate_hz: float = 30.0
    rgb_noise_std: float = 2.0  # DN (0..255 scale) per channel
    depth_noise_std0_m: float = 0.0015  # m, std at zero range
    depth_noise_std_per_m: float = 0.0012  # m of std per m of range

    def __post_init__(self) -> None:
        def need(ok: bool, key: str, rule: str) -> None:
            if not ok:
                raise ValueError(f"{key} must be {rule}, got {getattr(self, key)!r}")

        for key in ("width_px", "height_px"):
            v = getattr(self, key)
            need(isinstance(v, int) and not isinstance(v, bool) and 8 <= v <= 8192, key, "an integer in [8, 8192]")
        for key in self.__dataclass_fields__:
            need(math.isfinite(getattr(self, key)), key, "finite")
        need(self.fx_px > 0, "fx_px", "> 0")
        need(self.fy_px > 0, "fy_px", "> 0")
        need(0 < self.depth_min_m < self.depth_max_m <= 65.0, "depth_min_m", "in (0, depth_max_m), depth_max_m <= 65")
        need(self.rate_hz > 0, "rate_hz", "> 0")
        for key in ("rgb_noise_std", "depth_noise_std0_m", "depth_noise_std_per_m"):
            need(getattr(self, key) >= 0, key, ">= 0")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def depth_noise_std_m(self, z_m):
        """Std of the depth noise at range z_m (m), the documented L515-like model."""
        return self.depth_noise_std0_m + self.depth_noise_std_per_m * np.asarray(z_m)


class _BoxModel:
    """Geometry and top-face texture pyramid of one ground robot (built once)."""

    # faces as corner indices into corners_o (the sides, then the top) and their outward normals
    FACES = ((0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7))
    NORMALS_O = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    FACE_INDEX = tuple(np.array(f) for f in FACES)
    TOP = 4

    def __init__(self, robot: GroundRobot) -> None:
        l, w, h = robot.size_m
        xs, ys = np.array([l, l, -l, -l]) / 2, np.array([-w, w, w, -w]) / 2
        self.corners_o = np.concatenate([np.stack([xs, ys, np.zeros(4)], 1), np.stack([xs, ys, np.full(4, h)], 1)])
        self.robot = robot
        self.colour = np.asarray(robot.colour_rgb, dtype=float)
        self.top_pyramid = _top_texture_pyramid(robot)


def _top_texture_pyramid(robot: GroundRobot) -> list[np.ndarray]:
    """Top face image (RGB), rows front (+x) to back, columns left (+y) to right: white, with the tag
    centred (the white margin is the tag's quiet zone); halved per pyramid level."""
    l, w, _ = robot.size_m
    tag = robot.tag
    hp, wp = int(round(l * _TOP_PX_PER_M)), int(round(w * _TOP_PX_PER_M))
    top = np.full((hp, wp, 3), 255, np.uint8)
    side = int(round(tag.size_m * _TOP_PX_PER_M))
    r0, c0 = (hp - side) // 2, (wp - side) // 2
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, tag.dictionary))
    top[r0 : r0 + side, c0 : c0 + side] = cv2.aruco.generateImageMarker(d, tag.id, side, borderBits=1)[:, :, None]
    levels = [top]
    while min(levels[-1].shape[:2]) > 16:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


class Camera:
    """Renders RGB (uint8, R,G,B order) and depth (uint16 mm) of ``world`` and ``objects`` from a camera pose."""

    def __init__(
        self,
        spec: CameraSpec,
        world: World,
        objects: Sequence[GroundRobot] = (),
        rng: np.random.Generator | None = None,
        errors: CameraErrors | None = None,
    ) -> None:
        self.spec = spec
        self.world = world
        self._boxes = [_BoxModel(o) for o in objects]
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.errors = errors if errors is not None else CameraErrors.legacy(spec)
        W, H = spec.width_px, spec.height_px
        self._a = ((np.arange(W) - spec.cx_px) / spec.fx_px).astype(np.float32)  # x/z of each column
        self._b = ((np.arange(H) - spec.cy_px) / spec.fy_px).astype(np.float32)  # y/z of each row
        self._a64, self._b64 = self._a.astype(float), self._b.astype(float)
        self._K = spec.K
        n = H * W
        # noise banks, drawn in this order (pixel noise, depth, then the latency stream) only for sources that are on
        std_dn = self.errors.pixel_noise_std_dn
        if std_dn > 0:
            rgb_noise = np.round(self.rng.normal(0.0, std_dn, 6 * n))
            self._rgb_pos = np.clip(rgb_noise, 0, 255).astype(np.uint8)
            self._rgb_neg = np.clip(-rgb_noise, 0, 255).astype(np.uint8)
        if self.errors.depth is not None:
            self._depth_bank = self.rng.standard_normal(2 * n, dtype=np.float32)
        lat_rng = np.random.default_rng(int(self.rng.integers(2**63))) if self.errors.latency is not None else None
        self.delay = FrameDelay(self.errors.latency, lat_rng)
        self._sky_img: np.ndarray | None = None
        self._depth_work: tuple[np.ndarray, ...] | None = None  # scratch buffers of _depth_to_mm
        self._faces_src: tuple | None = None  # world.faces that _face_corners / _face_normals were stacked from
        self._last_pose: tuple[float, np.ndarray] | None = None

    @property
    def objects(self) -> list[GroundRobot]:
        return [b.robot for b in self._boxes]

    # -- geometry ------------------------------------------------------------------------------

    def project(self, points_w_m, p_w_m, R_w_c) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and optical-axis depth z (N,) of world points (N, 3); z <= 0 is behind."""
        pts = np.atleast_2d(np.asarray(points_w_m, dtype=float))
        R_cv_w = (np.asarray(R_w_c, dtype=float) @ R_C_CV).T
        X = (pts - np.asarray(p_w_m, dtype=float)) @ R_cv_w.T
        z = X[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.spec.fx_px * X[:, 0] / z + self.spec.cx_px
            v = self.spec.fy_px * X[:, 1] / z + self.spec.cy_px
        uv = np.stack([u, v], 1)
        return uv, z

    # -- rendering -----------------------------------------------------------------------------

    def render(self, p_w_m, R_w_c, t_s: float, omega_c_rad_s=None) -> tuple[np.ndarray, np.ndarray]:
        """Frame at time t_s with the camera's errors: (rgb uint8 (H, W, 3) in R, G, B order, depth uint16
        (H, W) in mm, 0 = invalid). ``omega_c_rad_s``: the camera's angular velocity (rad/s, frame C) for
        motion blur; None = estimated from the previous render's pose (see the module doc)."""
        rgb, z = self.render_clean(p_w_m, R_w_c, t_s)
        R = np.asarray(R_w_c, dtype=float).reshape(3, 3)
        blur = self.errors.blur
        if blur is not None:
            if omega_c_rad_s is None:
                omega_c_rad_s = self._estimated_rate(R, t_s)
            rgb = self._apply_blur(rgb, blur, omega_c_rad_s)
        self._last_pose = (float(t_s), R.copy())
        return self._add_rgb_noise(rgb), self._depth_to_mm(z)

    def capture(self, p_w_m, R_w_c, t_s: float, omega_c_rad_s=None) -> float:
        """Render the frame captured at t_s (its timestamp) and queue it; returns its delivery time (s)."""
        rgb, depth = self.render(p_w_m, R_w_c, t_s, omega_c_rad_s)
        return self.delay.push(t_s, rgb, depth)

    def delivered(self, t_now_s: float) -> list[DeliveredFrame]:
        """Captured frames whose delivery time has come by t_now_s (s), oldest first (each returned once)."""
        return self.delay.pop_due(t_now_s)

    def _estimated_rate(self, R_w_c: np.ndarray, t_s: float) -> np.ndarray:
        """Angular velocity (rad/s, frame C) from the previous render's attitude; zero without a recent one."""
        if self._last_pose is None:
            return np.zeros(3)
        t0, R0 = self._last_pose
        dt = float(t_s) - t0
        if not 0.0 < dt <= _OMEGA_MAX_GAP_S:
            return np.zeros(3)
        return so3_log(R0.T @ R_w_c) / dt

    def _apply_blur(self, rgb: np.ndarray, blur, omega_c_rad_s) -> np.ndarray:
        w_cv = R_C_CV.T @ np.asarray(omega_c_rad_s, dtype=float).reshape(3)
        return apply_blur(rgb, self._K, w_cv, blur)

    def render_clean(self, p_w_m, R_w_c, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free frame: rgb uint8 (H, W, 3) and true depth float32 (H, W) in m (inf = nothing, <= 0 never)."""
        p = np.asarray(p_w_m, dtype=float).reshape(3)
        R_w_c = np.asarray(R_w_c, dtype=float).reshape(3, 3)
        if not (np.isfinite(p).all() and np.isfinite(R_w_c).all() and math.isfinite(t_s)):
            raise ValueError("camera pose and time must be finite")
        if abs(np.linalg.det(R_w_c) - 1.0) > 1e-3 or np.abs(R_w_c.T @ R_w_c - np.eye(3)).max() > 1e-3:
            raise ValueError("R_w_c must be a rotation matrix")
        W, H = self.spec.width_px, self.spec.height_px
        R_w_cv = R_w_c @ R_C_CV
        R_cv_w = R_w_cv.T
        if p[2] <= 1e-3:  # camera at or below the ground: nothing to see
            return np.zeros((H, W, 3), np.uint8), np.full((H, W), np.inf, np.float32)
        z = self._ground_depth(R_w_cv, p[2])
        if self.world.ground_uniform:
            grey = np.full((H, W), WHITE, np.uint8)
        else:
            grey = self._ground_image(R_cv_w, p, z)
        sky = self._sky_polygon(R_w_cv)
        if self.world.faces:
            self._draw_faces(R_cv_w, p, grey, z)
            rgb = cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)
            if sky is not None:  # what no face covers above the horizon: nothing hit, infinite depth
                if self._sky_img is None:
                    self._sky_img = np.empty((H, W, 3), np.uint8)
                    self._sky_img[:] = SKY_RGB
                cv2.copyTo(self._sky_img, cv2.compare(z, 3.0e38, cv2.CMP_GT), rgb)
        else:
            rgb = cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)
            if sky is not None:
                cv2.fillConvexPoly(rgb, sky, SKY_RGB, lineType=cv2.LINE_8, shift=4)
        for box in self._boxes:
            self._draw_box(box, R_cv_w, p, t_s, rgb, z)
        return rgb, z

    def _draw_faces(self, R_cv_w: np.ndarray, p: np.ndarray, grey: np.ndarray, z: np.ndarray) -> None:
        """Composite the world's box / wall faces into grey / z in place (z-buffer, nearest surface wins)."""
        s = self.spec
        fx, fy, cx, cy = s.fx_px, s.fy_px, s.cx_px, s.cy_px
        W, H = s.width_px, s.height_px
        faces = self.world.faces
        for i in self._candidate_faces(R_cv_w, p):
            face = faces[i]
            cw = face.corners_w_m
            if face.normal_w @ (p - cw[0]) <= 1e-9:
                continue  # back face (or seen edge-on)
            fcv = (cw - p) @ R_cv_w.T
            P = _near_clipped(fcv)
            if P is None:
                continue
            pts = P.tolist()
            u = [fx * x / zc + cx for x, _, zc in pts]
            v = [fy * y / zc + cy for _, y, zc in pts]
            roi = _pixel_roi(u, v, W, H)
            if roi is None:
                continue
            u0, v0, u1, v1 = roi
            w, h = u1 - u0, v1 - v0
            # the plane n . X = d (OpenCV frame): along the ray z (a, b, 1), 1 / z = (n0 a + n1 b + n2) / d
            n_cv = R_cv_w @ face.normal_w
            d = float(n_cv @ fcv[0])
            k0, k1, k2 = np.float32(n_cv[0] / d), np.float32(n_cv[1] / d), np.float32(n_cv[2] / d)
            zf = cv2.divide(1.0, k0 * self._a[None, u0:u1] + (k1 * self._b[v0:v1] + k2)[:, None])
            mask = _convex_mask(np.subtract(u, u0), np.subtract(v, v0), w, h)
            z_roi = z[v0:v1, u0:u1]
            cv2.bitwise_and(mask, cv2.compare(zf, z_roi, cv2.CMP_LT), dst=mask)
            g_roi = grey[v0:v1, u0:u1]
            if face.value is not None:
                cv2.copyTo(np.full((h, w), face.value, np.uint8), mask, g_roi)
            else:
                cv2.copyTo(self._face_texture(face, fcv, P, (u0, v0, w, h)), mask, g_roi)
            cv2.copyTo(zf, mask, z_roi)

    def _candidate_faces(self, R_cv_w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Indices of the world faces that may be drawn: the per-face culling tests of :meth:`_draw_faces`
        (back face, behind the near plane, wholly outside the image) for all faces at once, with margins
        far above rounding (1e-6 m, 1e-3 px) so that only faces those exact tests reject are dropped.

        Outside the image: all corners beyond one side plane of the view frustum, e.g. u > W for z > 0 is
        the half-space fx x + (cx - W) z > 0; the near-clipped polygon lies in the corners' convex hull,
        so it is beyond that side too."""
        if self._faces_src is not self.world.faces:
            faces = self.world.faces
            self._face_corners = np.array([f.corners_w_m for f in faces], float).reshape(-1, 4, 3)
            self._face_normals = np.array([f.normal_w for f in faces], float).reshape(-1, 3)
            self._faces_src = faces
        C, N = self._face_corners, self._face_normals
        s = self.spec
        front = np.einsum("fi,fi->f", N, p - C[:, 0]) > 1e-9 - 1e-6
        X = (C - p) @ R_cv_w.T  # (F, 4, 3) corners in the OpenCV frame
        x, y, z = X[..., 0], X[..., 1], X[..., 2]
        ahead = z.max(axis=1) >= _NEAR_M - 1e-6
        out = np.all(s.fx_px * x + (s.cx_px + 1.001) * z < -1e-6, axis=1)  # u < -1.001 px
        out |= np.all(s.fx_px * x + (s.cx_px - s.width_px - 0.001) * z > 1e-6, axis=1)  # u > W + 0.001 px
        out |= np.all(s.fy_px * y + (s.cy_px + 1.001) * z < -1e-6, axis=1)
        out |= np.all(s.fy_px * y + (s.cy_px - s.height_px - 0.001) * z > 1e-6, axis=1)
        return np.flatnonzero(front & ahead & ~out)

    def _face_texture(self, face, fcv: np.ndarray, P: np.ndarray, roi) -> np.ndarray:
        """A face's texture warped into the ROI (u0, v0, w, h) by its plane's exact homography, from the pyramid
        level with 1-2 texels per pixel at the visible part's typical depth."""
        u0, v0, w, h = roi
        zs = P[:, 2]
        z_typ = math.sqrt(max(float(zs.min()), _NEAR_M) * float(zs.max()))
        texels_per_px = z_typ / (self.spec.fx_px * face.m_per_px)
        levels = face.pyramid
        k = min(max(math.floor(math.log2(max(texels_per_px, 1.0))), 0), len(levels) - 1)
        tex = levels[k]
        lh, lw = tex.shape
        o, e_u, e_v = fcv[0], fcv[1] - fcv[0], fcv[3] - fcv[0]
        M = _columns(e_u / lw, e_v / lh, o + 0.5 * e_u / lw + 0.5 * e_v / lh)  # texel centre -> camera
        H_tex_to_roi = np.array([[1.0, 0.0, -u0], [0.0, 1.0, -v0], [0.0, 0.0, 1.0]]) @ self._K @ M
        return cv2.warpPerspective(
            tex, np.linalg.inv(H_tex_to_roi), (w, h),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE,
        )  # fmt: skip

    def _ground_image(self, R_cv_w: np.ndarray, p: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Grey ground image: the texture warped by the plane's homography, from the texture pyramid
        level that gives 1-2 texels per pixel, chosen per band of rows (nearest mip, against aliasing)."""
        t = -R_cv_w @ p
        H_world_to_img = self._K @ np.column_stack([R_cv_w[:, 0], R_cv_w[:, 1], t])
        H_img_to_tex = np.linalg.inv(H_world_to_img @ self.world.texture_to_world)
        W, H = self.spec.width_px, self.spec.height_px
        levels = self.world.pyramid or (self.world.texture,)
        # texels per pixel along the ray's slant at the nearest point of each row: r^2 / (f h m)
        z_near = z.min(axis=1).astype(float)
        r2 = z_near**2 * (1.0 + self._b.astype(float) ** 2)
        with np.errstate(invalid="ignore", over="ignore"):
            fp = r2 / (self.spec.fy_px * p[2] * self.world.layout.m_per_px)
        lvl = np.where(np.isfinite(fp), np.floor(np.log2(np.maximum(fp, 1.0))), len(levels) - 1)
        lvl = np.clip(lvl, 0, len(levels) - 1).astype(int)
        out = np.empty((H, W), np.uint8)
        starts = np.flatnonzero(np.diff(lvl, prepend=-1))
        for v0, v1 in zip(starts, [*starts[1:], H]):
            k = int(lvl[v0])
            s = 0.5**k  # level-0 texel x -> level-k texel (x + 0.5) s - 0.5
            M = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]]) @ H_img_to_tex
            M = M @ np.array([[1.0, 0.0, 0.0], [0.0, 1.0, float(v0)], [0.0, 0.0, 1.0]])  # band row -> image row
            cv2.warpPerspective(
                levels[k], M, (W, int(v1 - v0)), dst=out[v0:v1],
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=WHITE,
            )  # fmt: skip
        return out

    def _ground_depth(self, R_w_cv: np.ndarray, height_m: float) -> np.ndarray:
        """Optical-axis depth of the plane z = 0 along each pixel's ray; inf where the ray misses it."""
        r = R_w_cv[2].astype(np.float32)  # world-z component of the ray (a, b, 1)
        ra, rb = r[0] * self._a, r[1] * self._b + r[2]
        z = ra[None, :] + rb[:, None]  # the denominator, then z in place
        # float32 addition is monotonic in each term, so the largest denominator is ra.max() + rb.max()
        if ra.max() + rb.max() < 0:  # every ray descends to the ground
            return np.divide(np.float32(-height_m), z, out=z)
        miss = z >= 0
        with np.errstate(divide="ignore"):
            np.divide(np.float32(-height_m), z, out=z)
        np.copyto(z, np.inf, where=miss)
        return z

    def _sky_polygon(self, R_w_cv: np.ndarray) -> np.ndarray | None:
        """Image region whose rays do not descend (r . d >= 0), as a polygon in 1/16 px, or None."""
        r = R_w_cv[2]
        W, H = self.spec.width_px, self.spec.height_px
        ku, kv = r[0] / self.spec.fx_px, r[1] / self.spec.fy_px
        k0 = r[2] - ku * self.spec.cx_px - kv * self.spec.cy_px

        def f(u, v):  # r . ((u - cx) / fx, (v - cy) / fy, 1), affine in (u, v)
            return ku * u + kv * v + k0

        rect = [(-0.5, -0.5), (W - 0.5, -0.5), (W - 0.5, H - 0.5), (-0.5, H - 0.5)]
        poly = _clip_polygon(rect, f)
        if len(poly) < 3:
            return None
        return np.round(np.asarray(poly) * 16).astype(np.int32)

    def _draw_box(self, box: _BoxModel, R_cv_w: np.ndarray, p_w_m: np.ndarray, t_s: float, rgb, z) -> None:
        """Draw one box robot into rgb / z in place (visible faces, depth-tested against z)."""
        robot = box.robot
        yaw = robot.yaw_rad(t_s)
        R_w_o = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        base_w = robot.position_w_m(t_s) - np.array([0.0, 0.0, robot.height_m / 2])
        corners_w = base_w + box.corners_o @ R_w_o.T
        corners_cv = (corners_w - p_w_m) @ R_cv_w.T
        if np.all(corners_cv[:, 2] < _NEAR_M):
            return
        if np.all(corners_cv[:, 2] > _NEAR_M):  # wholly in front: cull if wholly outside the image
            uv_all = corners_cv[:, :2] / corners_cv[:, 2:] @ self._K[:2, :2].T + self._K[:2, 2]
            size = np.array([self.spec.width_px, self.spec.height_px])
            if np.any(np.all(uv_all < 0, axis=0)) or np.any(np.all(uv_all > size, axis=0)):
                return
        normals_w = _BoxModel.NORMALS_O @ R_w_o.T
        s = self.spec
        fx, fy, cx, cy, W, H = s.fx_px, s.fy_px, s.cx_px, s.cy_px, s.width_px, s.height_px
        for k, face in enumerate(_BoxModel.FACES):
            n_w = normals_w[k]
            if n_w @ (p_w_m - corners_w[face[0]]) <= 1e-9:
                continue  # back face
            fcv = corners_cv[_BoxModel.FACE_INDEX[k]]
            P = _near_clipped(fcv)
            if P is None:
                continue
            pts = P.tolist()
            u = [x / zc * fx + cx for x, _, zc in pts]
            v = [y / zc * fy + cy for _, y, zc in pts]
            roi = _pixel_roi(u, v, W, H)
            if roi is None:
                continue
            u0, v0, u1, v1 = roi
            # per pixel: the ray's hit on the face plane, in face coordinates (s, t) along its two edges;
            # the pixel shows this face where the hit lies inside the rectangle and nearer than what is there
            n_cv = R_cv_w @ n_w
            o, e_s, e_t = fcv[0], fcv[1] - fcv[0], fcv[3] - fcv[0]
            a, b = self._a64[None, u0:u1], self._b64[v0:v1, None]
            with np.errstate(divide="ignore", invalid="ignore"):
                zf = n_cv[0] * a + n_cv[1] * b
                zf += n_cv[2]
                np.divide(float(n_cv @ o), zf, out=zf)
                # rel = (zf a - o0, zf b - o1, zf - o2); fs, ft = rel . e_s / |e_s|^2, rel . e_t / |e_t|^2
                rel = zf * a
                rel -= o[0]
                fs, ft = rel * e_s[0], rel * e_t[0]
                tmp = np.empty_like(zf)
                np.multiply(zf, b, out=rel)
                rel -= o[1]
                fs += np.multiply(rel, e_s[1], out=tmp)
                ft += np.multiply(rel, e_t[1], out=tmp)
                np.subtract(zf, o[2], out=rel)
                fs += np.multiply(rel, e_s[2], out=tmp)
                ft += np.multiply(rel, e_t[2], out=tmp)
                fs /= e_s @ e_s
                ft /= e_t @ e_t
                # inside: zf > 0 and 0 <= fs, ft <= 1 (a NaN fails, as it fails each comparison)
                upd = zf > 0
                cond = np.empty_like(upd)
                upd &= np.greater_equal(np.minimum(fs, ft, out=tmp), 0, out=cond)
                upd &= np.less_equal(np.maximum(fs, ft, out=tmp), 1, out=cond)
            zf = zf.astype(np.float32)
            z_roi = z[v0:v1, u0:u1]
            upd &= np.less(zf, z_roi, out=cond)
            if not upd.any():
                continue
            rgb_roi = rgb[v0:v1, u0:u1]
            mask = upd.view(np.uint8)
            if k == _BoxModel.TOP:
                cv2.copyTo(self._top_face_image(box, fcv, (u0, v0, u1, v1)), mask, rgb_roi)
            else:
                shade = 0.55 + 0.45 * max(0.0, float(n_w @ _LIGHT_W))
                colour = np.clip(box.colour * shade, 0, 255).astype(np.uint8)
                cv2.copyTo(np.full((*mask.shape, 3), colour, np.uint8), mask, rgb_roi)
            cv2.copyTo(zf, mask, z_roi)

    def _top_face_image(self, box: _BoxModel, face_cv: np.ndarray, roi) -> np.ndarray:
        """The top-face texture warped into the ROI (u0, v0, u1, v1) by the face plane's exact homography.

        ``face_cv`` = top corners 4, 5, 6, 7 = body (+x -y), (+x +y), (-x +y), (-x -y) in the OpenCV
        frame. Texture origin at corner 5 (front left), columns toward -y, rows toward -x, so that
        seen from above with the front up the tag is not mirrored.
        """
        u0, v0, u1, v1 = roi
        o, e_u, e_v = face_cv[1], face_cv[0] - face_cv[1], face_cv[2] - face_cv[1]
        levels = box.top_pyramid
        # the pyramid level with 1-2 texels per image pixel (less aliasing far away)
        px_per_m = self.spec.fx_px / max(float(np.mean(face_cv[:, 2])), _NEAR_M)
        level = min(max(int(np.floor(np.log2(max(_TOP_PX_PER_M / px_per_m, 1.0)))), 0), len(levels) - 1)
        tex = levels[level]
        lh, lw = tex.shape[:2]
        # texel centre (s, t) -> o + (s + 0.5) / lw e_u + (t + 0.5) / lh e_v  -> image via K
        M = _columns(e_u / lw, e_v / lh, o + 0.5 * e_u / lw + 0.5 * e_v / lh)
        H_tex_to_roi = np.array([[1.0, 0.0, -u0], [0.0, 1.0, -v0], [0.0, 0.0, 1.0]]) @ self._K @ M
        return cv2.warpPerspective(
            tex, np.linalg.inv(H_tex_to_roi), (u1 - u0, v1 - v0),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE,
        )  # fmt: skip

    # -- noise ---------------------------------------------------------------------------------

    def _add_rgb_noise(self, rgb: np.ndarray) -> np.ndarray:
        if self.errors.pixel_noise_std_dn == 0:
            return rgb
        n = rgb.size
        off = int(self.rng.integers(0, self._rgb_pos.size - n))
        # saturate(rgb + noise) as two saturating uint8 ops: per element only one of pos / neg is non-zero
        out = cv2.add(rgb, self._rgb_pos[off : off + n].reshape(rgb.shape))
        return cv2.subtract(out, self._rgb_neg[off : off + n].reshape(rgb.shape), dst=out)

    def _depth_to_mm(self, z_m: np.ndarray) -> np.ndarray:
        s, de = self.spec, self.errors.depth
        if self._depth_work is None or self._depth_work[0].shape != z_m.shape:
            self._depth_work = (np.empty(z_m.shape, np.float32), np.empty(z_m.shape, np.uint8),
                                np.empty(z_m.shape, np.uint16))  # fmt: skip
        zn, valid, mm = self._depth_work  # scratch (never returned): noisy depth (m), valid mask, depth (mm)
        if de is None:
            zn = z_m
        else:
            n = z_m.size
            off = int(self.rng.integers(0, self._depth_bank.size - n))
            noise = self._depth_bank[off : off + n].reshape(z_m.shape)
            # inf (nothing) stays inf or becomes NaN, both fail the range test
            if de.std_per_m2 == 0 and de.bias_per_m == 0:  # zn = z + (std0 + k z) n
                cv2.scaleAdd(cv2.multiply(z_m, noise, dst=zn), de.std_per_m, z_m, dst=zn)
                cv2.scaleAdd(noise, de.std0_m, zn, dst=zn)
            else:  # zn = (1 + bias) z + (std0 + k1 z + k2 z^2) n, std computed in zn
                cv2.addWeighted(cv2.multiply(z_m, z_m, dst=zn), de.std_per_m2, z_m, de.std_per_m, de.std0_m, dst=zn)
                cv2.addWeighted(z_m, 1.0 + de.bias_per_m, cv2.multiply(zn, noise, dst=zn), 1.0, 0.0, dst=zn)
        cv2.inRange(zn, s.depth_min_m, s.depth_max_m, dst=valid)
        cv2.multiply(zn, 1000.0, dst=mm, dtype=cv2.CV_16U)  # rounds to whole mm
        return cv2.copyTo(mm, valid)  # a new array, 0 where not valid


_NEXT_VERTEX = {n: np.r_[1:n, 0] for n in range(3, 33)}  # index of each vertex's successor, for n corners


def _convex_mask(x: np.ndarray, y: np.ndarray, w: int, h: int) -> np.ndarray:
    """uint8 (h, w) mask, 1 where the pixel centre (integer coordinates) lies inside the convex polygon with
    vertices (x, y) (px, in order; boundary included): the exact coverage rule, per row the span between
    the polygon's edges at the row's centre line."""
    x0, y0 = np.asarray(x, float), np.asarray(y, float)
    nxt = _NEXT_VERTEX.get(len(x0))
    if nxt is None:  # more corners than a clipped quad has
        nxt = np.r_[1 : len(x0), 0]
    x1, y1 = x0[nxt], y0[nxt]
    dy = y1 - y0
    keep = dy != 0
    x0, y0, x1, dy = x0[keep], y0[keep], x1[keep], dy[keep]
    rows = np.arange(h, dtype=float)
    t = (rows[None, :] - y0[:, None]) / dy[:, None]  # (edges, rows)
    xs = x0[:, None] + t * (x1 - x0)[:, None]
    ok = t >= 0.0
    ok &= t <= 1.0
    lo = np.ceil(xs.min(axis=0, initial=np.inf, where=ok) - 1e-9)
    end = np.floor(xs.max(axis=0, initial=-np.inf, where=ok) + 1e-9)
    # per row the columns lo <= c <= hi, as the half-open int16 span [lo, hi + 1) clipped to the ROI
    end += 1.0
    for q in (lo, end):
        np.maximum(q, 0.0, out=q)
        np.minimum(q, w, out=q)
    cols = np.arange(w, dtype=np.int16)[None, :]
    mask = cols >= lo.astype(np.int16)[:, None]
    mask &= cols < end.astype(np.int16)[:, None]
    return mask.view(np.uint8)


def _pixel_roi(u, v, width_px: int, height_px: int) -> tuple[int, int, int, int] | None:
    """The image ROI (u0, v0, u1, v1), half-open, of a polygon's projected corners ``u``, ``v`` (px), or None
    when it misses the image. Widened to at least 2 columns (inside the image): OpenCV's Python binding reads
    an array of shape (1, 1) or (4, 1) as a scalar (a 1-pixel ROI raised in ``copyTo``). Every pixel of a ROI is
    drawn by the exact per-pixel rules, so the extra column changes nothing."""
    u0, v0 = max(math.floor(min(u)), 0), max(math.floor(min(v)), 0)
    u1, v1 = min(math.ceil(max(u)) + 1, width_px), min(math.ceil(max(v)) + 1, height_px)
    if u0 >= u1 or v0 >= v1:
        return None
    if u1 - u0 == 1:
        u0, u1 = (u0, u1 + 1) if u1 < width_px else (u0 - 1, u1)
    return u0, v0, u1, v1


def _columns(*cols: np.ndarray) -> np.ndarray:
    """The (3, n) matrix with these columns, as ``np.column_stack`` gives it (C order), with less overhead."""
    M = np.empty((3, len(cols)))
    for j, c in enumerate(cols):
        M[:, j] = c
    return M


def _near_clipped(fcv: np.ndarray) -> np.ndarray | None:
    """A face's corners (OpenCV camera frame, m) clipped to z >= _NEAR_M; None when nothing is left."""
    zs = fcv[:, 2].tolist()
    if min(zs) >= _NEAR_M:
        return fcv
    if max(zs) < _NEAR_M:
        return None
    P = _clip_polygon(fcv.tolist(), lambda *X: X[2] - _NEAR_M)
    return np.array(P) if len(P) >= 3 else None


def _clip_polygon(poly, f) -> list[tuple[float, ...]]:
    """Sutherland-Hodgman clip of a convex polygon (list of points) to the half-space f(*point) >= 0 (f affine)."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        fa, fb = f(*a), f(*b)
        if fa >= 0:
            out.append(tuple(a))
        if (fa >= 0) != (fb >= 0):
            s = fa / (fa - fb)
            out.append(tuple(x + s * (y - x) for x, y in zip(a, b)))
    return out
