"""Figures of evaluated cells (Figs. 5 and 7 of the paper) and of flown missions (``slot-companion plot``).

One set of drawing functions, fed by two loaders: :func:`load_cell` (a lockstep cell's ``.npz``,
``evaluation.artifacts``) and :func:`load_flight` (a daemon flight log, JSON Lines, with the SITL's
ground-truth log when given). Both give a :class:`Track`: world ENU (m), seconds. matplotlib with
the Agg backend (files only, no screen).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@dataclass
class Track:
    """What the figures draw; missing series are empty arrays."""

    name: str
    t: np.ndarray  # s
    vehicle: np.ndarray  # (N, 3) m, the vehicle (truth when known, else the estimate flown on)
    obj: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) object truth at t
    obj_est: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) the object filter's estimate
    tr_p: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) m^2
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) m
    in_view: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) 1 when the object is in the image
    loc_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # s, the localization's frames
    loc_est: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) estimated camera position
    loc_true: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) true camera position
    cycle_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) control-cycle time
    events: list = field(default_factory=list)  # [(t_s, name)] failsafes and mission events


def load_cell(npz_path: str | Path, name: str | None = None) -> Track:
    """A lockstep cell's series (``artifacts.write_cell``)."""
    d = np.load(npz_path)
    g = lambda k, shape=(0,): d[k] if k in d else np.zeros(shape)  # noqa: E731
    return Track(name or Path(npz_path).stem, d["t"], d["p"], d["obj"], d["obj_est"], d["tr_p"], d["dist"],
                 d["in_image"], g("vo_t"), g("vo_p", (0, 3)), g("vo_p_true", (0, 3)))  # fmt: skip


def _nan3(v) -> list[float]:
    return [np.nan] * 3 if v is None else [np.nan if x is None else float(x) for x in v]


def load_flight(log_path: str | Path, ground_truth: str | Path | None = None) -> Track:
    """A daemon flight log (``runtime.flight_log``) and, if given, the SITL ground truth (``slot-sitl --log``).

    Times are the flight log's (s since the daemon started); the ground truth is on the SITL's clock,
    aligned by its first OFFBOARD sample to the first tracking cycle. Lines that do not parse are skipped.
    """
    from ..runtime.flight_log import read_flight_log

    t, veh, obj_est, tr_p, cyc, events = [], [], [], [], [], []
    first_track = None
    _, records = read_flight_log(log_path)
    for r in records:
        kind = r.get("kind")
        if kind == "event":
            events.append((float(r.get("t_s") or 0.0), str(r.get("event"))))
        if kind != "cycle" or "status" not in r:
            continue
        st = r["status"] or {}
        nav = st.get("nav") or {}
        o = st.get("object") or {}
        t.append(float(r["t_s"]))
        veh.append(_nan3(nav.get("p_w_m")))
        obj_est.append(_nan3(o.get("p_w_m")))
        tr_p.append(np.nan if o.get("tr_p_m2") is None else float(o["tr_p_m2"]))
        cyc.append(float(r.get("cycle_ms") or np.nan))
        if first_track is None and st.get("mode") == "track":
            first_track = float(r["t_s"])
    if not t:
        raise ValueError(f"{log_path}: no control cycles in the flight log")
    tr = Track(Path(log_path).stem, np.asarray(t), np.asarray(veh), obj_est=np.asarray(obj_est),
               tr_p=np.asarray(tr_p), cycle_ms=np.asarray(cyc), events=events)  # fmt: skip
    if ground_truth is not None:
        _add_ground_truth(tr, ground_truth, first_track)
    return tr


def _add_ground_truth(tr: Track, path, first_track: float | None) -> None:
    from sitl.runner import ground_truth_samples  # evaluation may read the SITL's logs

    gt_t, gt_p, gt_o, gt_off = [], [], [], None
    for r in ground_truth_samples(path):
        gt_t.append(float(r["t_s"]))
        gt_p.append(_nan3(r.get("pos_w_m")))
        gt_o.append(_nan3(r.get("object_pos_w_m")))
        if gt_off is None and r.get("mode") == "OFFBOARD":
            gt_off = float(r["t_s"])
    if not gt_t:
        return
    offset = (gt_off - first_track) if gt_off is not None and first_track is not None else 0.0
    ts = np.asarray(gt_t) - offset
    P, O = np.asarray(gt_p), np.asarray(gt_o)
    tr.vehicle = np.column_stack([np.interp(tr.t, ts, P[:, i]) for i in range(3)])
    tr.obj = np.column_stack([np.interp(tr.t, ts, O[:, i]) for i in range(3)])
    tr.dist = np.linalg.norm(tr.vehicle - tr.obj, axis=1)


def fig_chase(tracks: list[Track], path: Path, title: str, band: tuple[float, float] | None = None) -> str:
    """Fig. 5-like: (x, y) of the object and of each track's vehicle; tr(P) and distance over time."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    for i, tr in enumerate(tracks):
        if i == 0 and len(tr.obj):
            ax.plot(tr.obj[:, 0], tr.obj[:, 1], "k--", lw=1.5, label="object")
        ax.plot(tr.vehicle[:, 0], tr.vehicle[:, 1], lw=1.2, label=tr.name)
    ax.set(xlabel="x (m, east)", ylabel="y (m, north)", title=title, aspect="equal")
    ax.legend(fontsize=8)
    for tr in tracks:
        axes[1].semilogy(tr.t, tr.tr_p, lw=1.2, label=tr.name)
        if len(tr.dist):
            axes[2].plot(tr.t, tr.dist, lw=1.2, label=tr.name)
    axes[1].set(xlabel="t (s)", ylabel="tr(P) (m²)", title="object uncertainty")
    axes[2].set(xlabel="t (s)", ylabel="distance (m)", title="vehicle-object distance")
    if band is not None:
        axes[2].axhspan(band[0], band[1], color="g", alpha=0.15, label="band")
    for a in axes[1:]:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def fig_localization(tracks: list[Track], path: Path, title: str) -> str:
    """Fig. 7-like: estimated vs true camera trajectory (x, y) per track, and the position error over time."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(tracks) + 1, figsize=(5 * (len(tracks) + 1), 4.5))
    for ax, tr in zip(axes, tracks):
        if len(tr.loc_true):
            ax.plot(tr.loc_true[:, 0], tr.loc_true[:, 1], "k-", lw=1.5, label="true")
            ax.plot(tr.loc_est[:, 0], tr.loc_est[:, 1], "r-", lw=1.0, label="estimated")
        ax.set(xlabel="x (m)", ylabel="y (m)", title=tr.name, aspect="equal")
        ax.legend(fontsize=8)
        if len(tr.loc_true):
            axes[-1].plot(tr.loc_t, np.linalg.norm(tr.loc_est - tr.loc_true, axis=1), lw=1.2, label=tr.name)
    axes[-1].set(xlabel="t (s)", ylabel="position error (m, unaligned)", title=title)
    axes[-1].legend(fontsize=8)
    axes[-1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def fig_flight(tr: Track, path: Path, band: tuple[float, float] | None = None) -> str:
    """A flown mission: trajectories, tr(P), distance band, object in view, cycle times, events."""
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    ax = axes[0, 0]
    if len(tr.obj):
        ax.plot(tr.obj[:, 0], tr.obj[:, 1], "k--", lw=1.5, label="object (truth)")
    ax.plot(tr.vehicle[:, 0], tr.vehicle[:, 1], lw=1.2, label="vehicle")
    if len(tr.obj_est):
        ax.plot(tr.obj_est[:, 0], tr.obj_est[:, 1], lw=0.8, alpha=0.7, label="object (estimate)")
    ax.set(xlabel="x (m)", ylabel="y (m)", title=tr.name, aspect="equal")
    ax.legend(fontsize=8)
    axes[0, 1].semilogy(tr.t, tr.tr_p)
    axes[0, 1].set(xlabel="t (s)", ylabel="tr(P) (m²)", title="object uncertainty")
    if len(tr.dist):
        axes[0, 2].plot(tr.t, tr.dist)
        if band is not None:
            axes[0, 2].axhspan(band[0], band[1], color="g", alpha=0.15)
    axes[0, 2].set(xlabel="t (s)", ylabel="m", title="distance to the object (truth)")
    seen = np.isfinite(tr.tr_p).astype(float) if not len(tr.in_view) else tr.in_view
    axes[1, 0].plot(tr.t, seen, drawstyle="steps-post")
    axes[1, 0].set(xlabel="t (s)", title="object in view" if len(tr.in_view) else "object estimate exists")
    if len(tr.cycle_ms):
        axes[1, 1].plot(tr.t, tr.cycle_ms, lw=0.6)
        axes[1, 1].axhline(10.0, color="r", lw=0.8)
    axes[1, 1].set(xlabel="t (s)", ylabel="ms", title="control cycle time (period 10 ms)")
    ax = axes[1, 2]
    for i, (te, name) in enumerate(tr.events):
        ax.axvline(te, color="r" if "failsafe" in name else "0.6", lw=0.8)
        ax.text(te, (i % 10) / 10, name, fontsize=6, rotation=90)
    ax.set(xlabel="t (s)", title="events", yticks=[])
    for a in axes.flat[1:5]:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def _snapshot_sheet(rows: list[dict], label: str, path: Path) -> str | None:
    """Fig. 6-like: the snapshots of the SL-MPC and PAMPC cells of ``label`` (seed 0) side by side, one row per time."""
    import cv2

    cols = []
    for low in ("sl_mpc", "pampc"):
        r = next((r for r in rows if r["label"] == label and r["low"] == low and r["seed"] == 0), None)
        cols.append(sorted(f for f in (r or {}).get("files", []) if f.endswith(".png")))
    n = min(len(c) for c in cols)
    if n == 0:
        return None
    lines = [cv2.hconcat([cv2.imread(cols[0][i]), cv2.imread(cols[1][i])]) for i in range(n)]
    sheet = cv2.vconcat(lines)
    sheet = cv2.resize(sheet, (sheet.shape[1] // 2, sheet.shape[0] // 2), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(path), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return str(path)


def make_figures(command: str, rows: list[dict], out_dir: Path) -> list[str]:
    """The figures of an ``eval`` command's single-seed rows (their cells' files), in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)

    def npz(r):
        return next((f for f in r.get("files", []) if f.endswith(".npz")), None)

    figs: list[str] = []
    labels = list(dict.fromkeys(r["label"] for r in rows))
    for label in labels:
        mine = [r for r in rows if r["label"] == label and r["seed"] == 0 and npz(r)]
        stem = label.replace(" ", "_").replace(",", "")
        if command == "table1":
            tracks = [load_cell(npz(r), r["high"]) for r in mine]
            if tracks:
                figs.append(fig_chase(tracks, out_dir / f"fig5_{stem}.png", f"Table I, {label}"))
        elif command == "table2":
            tracks = [load_cell(npz(r), r["low"]) for r in mine]
            if tracks:
                figs.append(fig_localization(tracks, out_dir / f"fig7_{stem}.png", f"Table II, {label}"))
                figs.append(fig_chase(tracks, out_dir / f"chase_{stem}.png", f"Table II, {label}"))
            sheet = _snapshot_sheet(rows, label, out_dir / f"fig6_{stem}.png")
            if sheet:
                figs.append(sheet)
        elif command == "run":
            tracks = [load_cell(npz(r), f"{r['high']} / {r['low']}") for r in mine]
            if tracks:
                figs.append(fig_chase(tracks, out_dir / f"chase_{stem}.png", label))
                figs.append(fig_localization(tracks, out_dir / f"localization_{stem}.png", label))
    return figs


def plot_flight_command(log: str, ground_truth: str | None, out: str | None) -> int:
    """``slot-companion plot``: one PNG next to the log (or in ``out``); 0 written, 2 unreadable input."""
    import sys

    try:
        tr = load_flight(log, ground_truth)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"error: cannot plot {log}: {exc}", file=sys.stderr)
        return 2
    out_dir = Path(out) if out else Path(log).parent
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        path = fig_flight(tr, out_dir / f"{Path(log).stem}.png")
    except OSError as exc:
        print(f"error: cannot write the plot: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0
