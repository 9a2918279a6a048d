"""Bounded world-frame feature map: what the view planner reads as p_f,0^i in (12).

Points (world ENU, m) are binned into cubic voxels of ``voxel_m``; a voxel holds one feature at
the running mean of the points that fell into it (its count capped so that it keeps following
a slowly corrected estimate). A feature not re-observed for ``max_age_s`` is dropped, and when
more than ``max_features`` remain the least recently seen go first. Time is an argument.
"""

from __future__ import annotations

import numpy as np

_OFFSET = 1 << 20  # voxel index offset: keys hold indices in [-2^20, 2^20) per axis
_BITS = 21
_MAX_COUNT = 20  # running-mean weight cap


class FeatureMap:
    """Voxel-thinned, aged-out set of world feature points."""

    def __init__(self, voxel_m: float, max_features: int, max_age_s: float) -> None:
        if not (voxel_m > 0 and max_features > 0 and max_age_s > 0):
            raise ValueError("voxel_m, max_features and max_age_s must be > 0")
        self.voxel_m = float(voxel_m)
        self.max_features = int(max_features)
        self.max_age_s = float(max_age_s)
        self.clear()

    @classmethod
    def from_config(cls, perception_cfg) -> FeatureMap:
        p = perception_cfg
        return cls(p.map_voxel_m, p.map_max_features, p.map_max_age_s)

    def clear(self) -> None:
        self._keys = np.zeros(0, np.int64)  # sorted
        self._pts = np.zeros((0, 3))
        self._count = np.zeros(0, np.int64)
        self._seen_s = np.zeros(0)

    def __len__(self) -> int:
        return len(self._keys)

    def _voxel_keys(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = np.floor(pts / self.voxel_m).astype(np.int64) + _OFFSET
        ok = np.all((idx >= 0) & (idx < (1 << _BITS)), axis=1)
        idx = idx[ok]
        return (idx[:, 0] << (2 * _BITS)) | (idx[:, 1] << _BITS) | idx[:, 2], ok

    def insert(self, points_w_m: np.ndarray, t_s: float) -> None:
        """Add observed points (N, 3) at time ``t_s`` (s); non-finite or far-out points are ignored."""
        pts = np.asarray(points_w_m, float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts):
            keys, ok = self._voxel_keys(pts)
            pts = pts[ok]
            # thin the batch: one mean point per voxel
            ukeys, inv, n_new = np.unique(keys, return_inverse=True, return_counts=True)
            mean_new = np.zeros((len(ukeys), 3))
            np.add.at(mean_new, inv, pts)
            mean_new /= n_new[:, None]
            # merge into existing voxels
            if len(self._keys):
                pos_c = np.minimum(np.searchsorted(self._keys, ukeys), len(self._keys) - 1)
                hit = self._keys[pos_c] == ukeys
            else:
                pos_c, hit = np.zeros(len(ukeys), np.int64), np.zeros(len(ukeys), bool)
            j = pos_c[hit]
            n_old = np.minimum(self._count[j], _MAX_COUNT)
            w_new = n_new[hit]
            self._pts[j] = (self._pts[j] * n_old[:, None] + mean_new[hit] * w_new[:, None]) / (n_old + w_new)[:, None]
            self._count[j] = n_old + w_new
            self._seen_s[j] = t_s
            miss = ~hit
            keys_all = np.concatenate([self._keys, ukeys[miss]])
            order = np.argsort(keys_all, kind="stable")
            self._keys = keys_all[order]
            self._pts = np.concatenate([self._pts, mean_new[miss]])[order]
            self._count = np.concatenate([self._count, n_new[miss]])[order]
            self._seen_s = np.concatenate([self._seen_s, np.full(int(miss.sum()), float(t_s))])[order]
        self.prune(t_s)

    def prune(self, t_s: float) -> None:
        """Drop features unseen for more than ``max_age_s``, then the oldest beyond ``max_features``."""
        keep = self._seen_s >= t_s - self.max_age_s
        if keep.sum() > self.max_features:
            newest = np.argsort(-np.where(keep, self._seen_s, -np.inf), kind="stable")[: self.max_features]
            keep = np.zeros_like(keep)
            keep[newest] = True
        if not keep.all():
            self._keys, self._pts = self._keys[keep], self._pts[keep]
            self._count, self._seen_s = self._count[keep], self._seen_s[keep]

    def points_w_m(self) -> np.ndarray:
        """(M, 3) feature positions in the world (m): p_f,0^i of (12). A copy."""
        return self._pts.copy()

    def last_seen_s(self) -> np.ndarray:
        """(M,) time (s) each feature of :meth:`points_w_m` was last observed."""
        return self._seen_s.copy()
