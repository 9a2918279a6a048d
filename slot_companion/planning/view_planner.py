"""View sequence generation, paper sec. IV-A: COFEE information (12)-(14) and a time-based RRT (15).

Information of a view c at path point p_b (12):
    I = sum_i vis(beta_i) M(p_b, p_f^i) + w_T vis(beta_T) M(p_b, p_T),
with beta the angle between c and the bearing to the point (13) and vis the soft visibility (14)
    vis(beta) = 1 / (1 + exp(-a cos(pi beta / (2 fov)))).
As written, cos(pi beta / (2 fov)) turns back up for beta > 2 fov (vis = 1/2 again at beta = 5 fov),
so beta is clamped to 2 fov here: vis falls monotonically from ~1 on the axis through 1/2 at the
fov edge to its floor 1/(1 + e^a) at 2 fov and beyond. Because M is rotation invariant,
tr(I) = sum_i vis(beta_i) tr M_i + w_T vis(beta_T) tr M_T, which is what the planner evaluates
(vectorized over candidate views x features); :func:`view_information` gives the full matrix.

The time-based RRT grows a tree of views forward in time, one level per path point p_b,k
(k = 1..N), from the current view c_0. An edge k -> k+1 keeps c_{k+1} . c_k > cos(delta_max) and
a node is added only if tr(I_k) > trace_min, so every root-to-level-N branch satisfies (15).
Views are sampled only inside the set the gimbal and the vehicle's yaw can reach (hover
attitude assumed): any azimuth (yaw, pan), elevation in [-tilt_max, -tilt_min] (tilt positive
looks down; without a tilt joint the elevation is 0). Each extension picks a tree node (with
probability ``FRONTIER_BIAS`` the deepest-level node with the largest min tr(I) on its branch,
otherwise the node nearest to a random reachable view at a random level), takes ``samples_per_step``
candidates in its delta_max cone (the node's own view, one steered toward the random view, one toward
the object as the time-based RRT steers toward its rendezvous target, the rest random), and keeps
the most informative admissible one. The search stops at the first full branch, at ``max_samples``
evaluated views, or when the time left on the injected clock (``time_budget_s``) would not cover
completing the best branch (at the mean extension time).
Without a full branch it returns the best partial one (deepest, then largest min tr(I)),
completed greedily (most informative view within delta_max at each step), flagged infeasible.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..estimation.measurement import fim_trace, fim_world

#: probability that an extension starts from the frontier (deepest level) rather than a random level
FRONTIER_BIAS = 0.75


def visibility(beta_rad: np.ndarray, fov_rad: float, a: float) -> np.ndarray:
    """vis(beta) of (14), with beta clamped to 2 fov so that it decreases monotonically."""
    arg = np.pi * np.minimum(np.asarray(beta_rad, dtype=float), 2.0 * fov_rad) / (2.0 * fov_rad)
    return 1.0 / (1.0 + np.exp(-a * np.cos(arg)))


def incidence_angles(views_w: np.ndarray, p_b_w: np.ndarray, points_w: np.ndarray) -> np.ndarray:
    """beta (13) in rad between each view (S, 3) (unit) and the bearing to each point (F, 3): (S, F)."""
    rel = np.asarray(points_w, dtype=float) - np.asarray(p_b_w, dtype=float)
    b = rel / np.maximum(np.linalg.norm(rel, axis=-1, keepdims=True), 1e-9)
    return np.arccos(np.clip(np.asarray(views_w, dtype=float) @ b.T, -1.0, 1.0))


@dataclass(frozen=True)
class InformationModel:
    """Parameters of (12)-(14): w_T, a, fov (half-angle, rad), e_rho, e_beta."""

    w_t: float
    vis_a: float
    fov_rad: float
    e_rho: float
    e_beta: float

    @classmethod
    def from_config(cls, cfg: Config) -> InformationModel:
        return cls(cfg.view_planner.w_t, cfg.view_planner.vis_a, cfg.camera.fov_rad,
                   cfg.sensor_model.e_rho, cfg.sensor_model.e_beta)  # fmt: skip

    def trace(
        self, views_w: np.ndarray, p_b_w: np.ndarray, features_w: np.ndarray, object_w: np.ndarray | None
    ) -> np.ndarray:
        """tr(I) (m^-2) of (12) for each view (S, 3) at p_b_w; features (F, 3); object (3,) or None: (S,)."""
        views = np.atleast_2d(views_w)
        total = np.zeros(views.shape[0])
        feats = np.asarray(features_w, dtype=float).reshape(-1, 3)
        if feats.shape[0]:
            vis = visibility(incidence_angles(views, p_b_w, feats), self.fov_rad, self.vis_a)
            total += vis @ fim_trace(p_b_w, feats, self.e_rho, self.e_beta)
        if object_w is not None and self.w_t > 0.0:
            obj = np.asarray(object_w, dtype=float).reshape(1, 3)
            vis_t = visibility(incidence_angles(views, p_b_w, obj)[:, 0], self.fov_rad, self.vis_a)
            total += self.w_t * vis_t * fim_trace(p_b_w, obj[0], self.e_rho, self.e_beta)
        return total


def view_information(
    model: InformationModel, view_w: np.ndarray, p_b_w: np.ndarray, features_w: np.ndarray,
    object_w: np.ndarray | None,
) -> np.ndarray:  # fmt: skip
    """The information matrix I (3, 3) of (12) for one view (m^-2), from the feature FIMs M (3)."""
    feats = np.asarray(features_w, dtype=float).reshape(-1, 3)
    c = np.asarray(view_w, dtype=float).reshape(1, 3)
    info = np.zeros((3, 3))
    if feats.shape[0]:
        vis = visibility(incidence_angles(c, p_b_w, feats)[0], model.fov_rad, model.vis_a)
        info += np.einsum("f,fij->ij", vis, fim_world(p_b_w, feats, model.e_rho, model.e_beta))
    if object_w is not None:
        vis_t = visibility(incidence_angles(c, p_b_w, np.reshape(object_w, (1, 3)))[0, 0], model.fov_rad, model.vis_a)
        info += model.w_t * vis_t * fim_world(p_b_w, object_w, model.e_rho, model.e_beta)
    return info


@dataclass(frozen=True)
class ViewSequence:
    """Result of one planning call: views c_k* (N, 3) for k = 1..N, their tr(I_k) (N,) in m^-2,
    whether (15) holds, the number of evaluated views, the tree size, the time used (s), and whether the
    search ended on its time budget without a full branch (``timed_out``: infeasible for want of time)."""

    views_w: np.ndarray
    traces: np.ndarray
    feasible: bool
    samples: int
    nodes: int
    elapsed_s: float
    timed_out: bool = False


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


class ViewPlanner:
    """The time-based RRT of (15). ``rng`` (seeded from ``view_planner.seed`` by default) persists
    across calls; ``clock`` (seconds, default ``time.perf_counter``) enforces the time budget."""

    def __init__(
        self,
        cfg: Config,
        rng: np.random.Generator | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        vp = cfg.view_planner
        self.cfg = vp
        self.info = InformationModel.from_config(cfg)
        self.rng = rng if rng is not None else np.random.default_rng(vp.seed)
        self.clock = clock
        self.cos_delta = float(np.cos(vp.delta_max_rad))
        tilt = [j for j in cfg.gimbal.joints if j.axis == "tilt"]
        # reachable elevations of the optical axis (rad, positive up) at hover attitude
        self.elevation_range_rad = (-tilt[0].max_rad, -tilt[0].min_rad) if tilt else (0.0, 0.0)

    # ------------------------------------------------------------------ sampling
    def reachable(self, views_w: np.ndarray, tol_rad: float = 1e-9) -> np.ndarray:
        """True for unit views whose elevation the gimbal can reach (any azimuth: yaw is free)."""
        el = np.arcsin(np.clip(np.asarray(views_w)[..., 2], -1.0, 1.0))
        lo, hi = self.elevation_range_rad
        return (el >= lo - tol_rad) & (el <= hi + tol_rad)

    def _project(self, views: np.ndarray) -> np.ndarray:
        """Clamp the elevation of unit views into the reachable band, keeping their azimuth."""
        lo, hi = self.elevation_range_rad
        el = np.clip(np.arcsin(np.clip(views[:, 2], -1.0, 1.0)), lo, hi)
        az = np.arctan2(views[:, 1], views[:, 0])
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)

    def _random_reachable(self, n: int) -> np.ndarray:
        lo, hi = self.elevation_range_rad
        az = self.rng.uniform(-np.pi, np.pi, n)
        z = self.rng.uniform(np.sin(lo), np.sin(hi), n)  # uniform on the sphere's band
        r = np.sqrt(1.0 - z * z)
        return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)

    def _cone_samples(self, parent: np.ndarray, n: int, toward: tuple[np.ndarray, ...] = ()) -> np.ndarray:
        """n reachable views within delta_max of ``parent``; the first ones steered toward ``toward``."""
        d = self.cfg.delta_max_rad
        px, py, pz = parent
        if abs(pz) < 0.9:  # e1 = parent x e_z, e2 = parent x e1 (orthonormal tangent basis)
            e1 = np.array([py, -px, 0.0])
        else:  # parent x e_x
            e1 = np.array([0.0, pz, -py])
        e1 /= np.sqrt(e1 @ e1)
        e2 = np.array([py * e1[2] - pz * e1[1], pz * e1[0] - px * e1[2], px * e1[1] - py * e1[0]])
        gamma = d * np.sqrt(self.rng.uniform(0.0, 1.0, n))
        phi = self.rng.uniform(-np.pi, np.pi, n)
        sg = np.sin(gamma)
        out = (np.cos(gamma)[:, None] * parent
               + (sg * np.cos(phi))[:, None] * e1 + (sg * np.sin(phi))[:, None] * e2)  # fmt: skip
        for i, goal in enumerate(toward[:n]):
            c = float(parent @ goal)
            perp = goal - c * parent
            pn = np.sqrt(perp @ perp)
            if pn > 1e-9:
                g = min(float(np.arccos(np.clip(c, -1.0, 1.0))), d)
                out[i] = np.cos(g) * parent + np.sin(g) * perp / pn
        lo, hi = self.elevation_range_rad
        z = out[:, 2]
        outside = (z < np.sin(lo)) | (z > np.sin(hi))
        if np.any(outside):
            out[outside] = self._project(out[outside])
        return out[out @ parent > self.cos_delta - 1e-12]

    # ------------------------------------------------------------------ planning
    def select_features(self, features_w: np.ndarray, path_w: np.ndarray) -> np.ndarray:
        """The ``max_features`` features nearest to the path's centre (m)."""
        feats = np.asarray(features_w, dtype=float).reshape(-1, 3)
        feats = feats[np.all(np.isfinite(feats), axis=1)]
        if feats.shape[0] <= self.cfg.max_features:
            return feats
        d = np.linalg.norm(feats - np.mean(path_w, axis=0), axis=1)
        return feats[np.argpartition(d, self.cfg.max_features)[: self.cfg.max_features]]

    def _level_data(
        self, path: np.ndarray, feats: np.ndarray, objs: list[np.ndarray | None]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per path point k: unit bearings (N, F + 1, 3) to the features and the object, and their
        weights tr M (N, F + 1; w_T tr M_T for the object, 0 when there is none)."""
        m = self.info
        obj = np.array([o if o is not None else path[k] + [1.0, 0.0, 0.0] for k, o in enumerate(objs)])
        pts = np.concatenate([np.broadcast_to(feats, (len(path),) + feats.shape), obj[:, None, :]], axis=1)
        rel = pts - path[:, None, :]
        bearings = rel / np.maximum(np.linalg.norm(rel, axis=2, keepdims=True), 1e-9)
        weights = fim_trace(path[:, None, :], pts, m.e_rho, m.e_beta)
        has_obj = np.array([o is not None for o in objs])
        weights[:, -1] *= np.where(has_obj, m.w_t, 0.0)
        return bearings, weights

    def plan(
        self,
        view0_w: np.ndarray,
        path_w: np.ndarray,
        features_w: np.ndarray,
        object_w: np.ndarray | None = None,
    ) -> ViewSequence:
        """Views c_1..c_N along ``path_w`` (N, 3) = p_b,1..N, from the current view ``view0_w``.

        ``features_w`` (F, 3) the map features p_f,0 (m, world); ``object_w`` the predicted object
        positions p_T,k (N, 3) or (3,), or None when there is no object estimate.
        """
        t_start = self.clock()
        deadline = t_start + self.cfg.time_budget_s
        path = np.asarray(path_w, dtype=float).reshape(-1, 3)
        N = path.shape[0]
        if N == 0:
            raise ValueError("empty path")
        c0 = np.asarray(view0_w, dtype=float).ravel()
        if c0.shape != (3,) or not np.all(np.isfinite(c0)) or np.linalg.norm(c0) < 1e-9:
            raise ValueError(f"bad current view {view0_w!r}")
        c0 = c0 / np.linalg.norm(c0)
        if not np.all(np.isfinite(path)):
            raise ValueError("non-finite path")
        objs: list[np.ndarray | None]
        if object_w is None:
            objs = [None] * N
        else:
            o = np.asarray(object_w, dtype=float).reshape(-1, 3)
            o = np.vstack([o, np.repeat(o[-1:], max(0, N - o.shape[0]), axis=0)])
            objs = [row if np.all(np.isfinite(row)) else None for row in o[:N]]
        feats = self.select_features(features_w, path)
        bearings, weights = self._level_data(path, feats, objs)

        def score(k: int, views: np.ndarray) -> np.ndarray:  # tr(I) at path index k (level k + 1)
            beta = np.arccos(np.clip(views @ bearings[k].T, -1.0, 1.0))
            return visibility(beta, self.info.fov_rad, self.info.vis_a) @ weights[k]

        obj_bearing = [None if o is None else bearings[k, -1] for k, o in enumerate(objs)]
        n_ext = 0  # extensions so far: their mean time sizes the reserve for the greedy completion
        cap = self.cfg.max_samples
        S = self.cfg.samples_per_step
        trace_min = self.cfg.trace_min
        views = [c0]
        level = [0]
        parent = [-1]
        trace = [np.inf]
        min_trace = [np.inf]
        by_level: list[list[int]] = [[0]] + [[] for _ in range(N)]
        deepest = 0
        samples = 0
        goal = -1
        t_loop = self.clock()
        timed_out = False
        while samples < cap:
            now = self.clock()
            per_ext = (now - t_loop) / n_ext if n_ext else 0.0
            if now + per_ext * (N - deepest + 1) >= deadline:  # keep time to complete a partial branch
                timed_out = True
                break
            n_ext += 1
            target = self._random_reachable(1)[0]
            if self.rng.uniform() < FRONTIER_BIAS:  # deepest < N here: the loop stops at level N
                lev = deepest
                cands = by_level[lev]
                node = max(cands, key=lambda i: min_trace[i])
            else:
                lev = int(self.rng.integers(0, deepest + 1))
                cands = by_level[lev]
                node = cands[int(np.argmax(np.asarray([views[i] for i in cands]) @ target))]
            steer = (target,) if obj_bearing[lev] is None else (target, obj_bearing[lev])
            new = np.vstack([views[node][None, :], self._cone_samples(views[node], S - 1, steer)])
            tr = score(lev, new)
            samples += new.shape[0]
            best = int(np.argmax(tr))
            if tr[best] <= trace_min:
                continue
            views.append(new[best])
            level.append(lev + 1)
            parent.append(node)
            trace.append(float(tr[best]))
            min_trace.append(min(min_trace[node], float(tr[best])))
            by_level[lev + 1].append(len(views) - 1)
            deepest = max(deepest, lev + 1)
            if lev + 1 == N:
                goal = len(views) - 1
                break

        if goal >= 0:
            leaf = goal
        else:  # best partial branch: deepest, then the largest minimum information
            leaf = max(by_level[deepest], key=lambda i: min_trace[i])
        chain = []
        i = leaf
        while i > 0:
            chain.append(i)
            i = parent[i]
        chain.reverse()
        seq = [views[i] for i in chain]
        seq_tr = [trace[i] for i in chain]
        last = views[leaf]
        for k in range(len(seq), N):  # greedy completion (infeasible case only)
            steer = () if obj_bearing[k] is None else (obj_bearing[k],)
            cand = np.vstack([last[None, :], self._cone_samples(last, S - 1, steer)])
            ok = self.reachable(cand)
            cand = cand[ok] if np.any(ok) else cand
            tr = score(k, cand)
            b = int(np.argmax(tr))
            last = cand[b]
            seq.append(last)
            seq_tr.append(float(tr[b]))
            samples += cand.shape[0]
        views_out = np.asarray(seq)
        traces_out = np.asarray(seq_tr)
        return ViewSequence(
            views_w=views_out,
            traces=traces_out,
            feasible=bool(goal >= 0),
            samples=samples,
            nodes=len(views),
            elapsed_s=self.clock() - t_start,
            timed_out=timed_out,  # (a break on the budget leaves no full branch)
        )
