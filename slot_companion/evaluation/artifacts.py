"""Files of one evaluated cell: time series, TUM trajectories, camera snapshots and video with overlays.

- ``<slug>.npz``: the lockstep series the figures need (t, vehicle, camera and object truth, the
  object estimate, tr(P), distance, VO estimate and truth at its frames), world ENU, m, s.
- ``<slug>_gt.tum`` / ``<slug>_est.tum``: the true and the estimated camera trajectory at the VO's
  frames, TUM format (``t tx ty tz qx qy qz qw``, camera-to-world, paper camera frame), for ``evo``.
- snapshots / video: the delivered camera frame with the object's detection box (green) and the
  VO's inlier features (yellow) drawn in, from the perception snapshot of that very frame.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..geometry import R_CV_C, rot_to_quat
from ..perception.frames import Intrinsics


def write_tum(path: Path, t_s: np.ndarray, p_w_m: np.ndarray, R_w_c: np.ndarray) -> None:
    """TUM trajectory: one line ``t tx ty tz qx qy qz qw`` per pose (quaternion of R_w_c, x y z w)."""
    with open(path, "w") as f:
        for t, p, R in zip(t_s, p_w_m, R_w_c):
            w, x, y, z = rot_to_quat(np.asarray(R, float))
            f.write(f"{t:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}\n")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (N,), p (N, 3), q_xyzw (N, 4)) of a TUM file."""
    a = np.loadtxt(path, ndmin=2)
    return a[:, 0], a[:, 1:4], a[:, 4:8]


def vo_track(series: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """(t, p_est, R_est, p_true, R_true) at the cycles where a VO estimate arrived, or None."""
    idx = [i for i, p in enumerate(series["vo_p"]) if p is not None and all(v is not None for v in p)
           and series["vo_R"][i] is not None and series["R_cam_vo"][i] is not None]  # fmt: skip
    if len(idx) < 2:
        return None
    t = np.asarray(series["t"], float)[idx]
    return (t, np.array([series["vo_p"][i] for i in idx], float), np.array([series["vo_R"][i] for i in idx], float),
            np.array([series["p_cam_vo"][i] for i in idx], float),
            np.array([series["R_cam_vo"][i] for i in idx], float))  # fmt: skip


def write_cell(out_dir: Path, slug: str, result) -> list[str]:
    """The cell's series (npz) and TUM trajectories; returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    s = result.series
    files = []
    npz = out_dir / f"{slug}.npz"
    track = vo_track(s)
    arrays = {k: np.asarray(s[k], float) for k in ("t", "p", "p_cam", "obj", "obj_est", "tr_p", "dist", "nees",
                                                    "in_image")}  # fmt: skip
    if track is not None:
        arrays.update(vo_t=track[0], vo_p=track[1], vo_p_true=track[3])
    np.savez_compressed(npz, **arrays)
    files.append(str(npz))
    if track is not None:
        for name, p, R in (("gt", track[3], track[4]), ("est", track[1], track[2])):
            path = out_dir / f"{slug}_{name}.tum"
            write_tum(path, track[0], p, R)
            files.append(str(path))
    return files


def draw_overlay(rgb: np.ndarray, snap, intr: Intrinsics, label: str = "") -> np.ndarray:
    """BGR image of ``rgb`` with the detection box and the VO's inlier features of ``snap`` drawn in."""
    img = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    if snap is not None:
        box = (snap.info or {}).get("bbox_px")
        if box:
            cv2.rectangle(img, (int(box[0]), int(box[1])), (int(box[2]), int(box[3])), (0, 255, 0), 2)
        vo = snap.vo
        if vo is not None and not vo.lost and len(vo.points_w_m):
            X = ((np.asarray(vo.points_w_m, float) - vo.p_w_m) @ vo.R_w_c) @ R_CV_C.T  # OpenCV camera frame
            X = X[X[:, 2] > 0.05]
            u = intr.fx_px * X[:, 0] / X[:, 2] + intr.cx_px
            v = intr.fy_px * X[:, 1] / X[:, 2] + intr.cy_px
            for uu, vv in zip(u, v):
                if 0 <= uu < intr.width_px and 0 <= vv < intr.height_px:
                    cv2.circle(img, (int(uu), int(vv)), 2, (0, 255, 255), -1)
        text = f"{label}  t={snap.t_s:.1f}s  features {0 if vo is None or vo.lost else len(vo.points_w_m)}"
        cv2.rectangle(img, (0, 0), (img.shape[1], 22), (0, 0, 0), -1)  # readable on a white view
        cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


class FrameRecorder:
    """The lockstep ``on_frame`` hook: PNG snapshots at given times and / or an MP4 of every frame."""

    def __init__(self, config, snapshot_times_s=(), video: str | None = None, snapshot_dir: Path | None = None,
                 label: str = "") -> None:  # fmt: skip
        self.intr = Intrinsics.from_config(config.camera)
        self.times = sorted(float(t) for t in snapshot_times_s) if snapshot_dir is not None else []
        self.dir = snapshot_dir
        self.video_path = video
        self.label = label
        self.files: list[str] = []
        self._writer = None
        self._fps = float(config.camera.rate_hz)

    @property
    def active(self) -> bool:
        return bool(self.times) or self.video_path is not None

    def __call__(self, t_s: float, rgb: np.ndarray, snap, truth) -> None:
        if self.video_path is not None:
            img = draw_overlay(rgb, snap, self.intr, self.label)
            if self._writer is None:
                h, w = img.shape[:2]
                self._writer = cv2.VideoWriter(self.video_path, cv2.VideoWriter_fourcc(*"mp4v"), self._fps, (w, h))
                if not self._writer.isOpened():
                    raise OSError(f"cannot write the video {self.video_path}")
                self.files.append(self.video_path)
            self._writer.write(img)
        while self.times and t_s >= self.times[0]:
            ts = self.times.pop(0)
            assert self.dir is not None
            self.dir.mkdir(parents=True, exist_ok=True)
            path = self.dir / f"{self.label}_t{ts:05.1f}.png"
            cv2.imwrite(str(path), draw_overlay(rgb, snap, self.intr, self.label))
            self.files.append(str(path))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
