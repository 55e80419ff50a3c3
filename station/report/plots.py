"""The report's figures, as PNG bytes (matplotlib, no display)."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np

from shared.trajectory import Trajectory
from station.report.collect import MethodResult, SessionResult

# tab10 without its grey (index 7): a grey line is lost among the grid and the black truth
COLORS: list[tuple[float, ...]] = [
    tuple(c) for k, c in enumerate(plt.get_cmap("tab10")(np.arange(10))) if k != 7
]


def _png(fig: plt.Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def _anchored(r: MethodResult) -> Trajectory:
    """The estimate in the ground truth's frame, started at its first pose."""
    return r.origin.transform.apply(r.trajectory)


def _arena(ax: plt.Axes, s: SessionResult) -> None:
    ax.plot(s.gt.x, s.gt.y, "k-", lw=2.0, label=f"ground truth ({s.gt_source})")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)


def trajectory_figure(s: SessionResult, r: MethodResult, color: tuple[float, ...]) -> bytes:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    _arena(ax, s)
    est = _anchored(r)
    ax.plot(est.x, est.y, "-", color=color, lw=1.2, label=r.name)
    ax.set_title(
        f"{r.name}: mean position error {r.origin.ate.mean * 100:.1f} cm, "
        f"ATE {r.se2.ate.rmse * 100:.1f} cm"
    )
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _png(fig)


#: methods drawn in the overlays (the best by ATE): ten lines under one legend are a tangle
BEST_FEW = 3


def best_few(s: SessionResult, n: int = BEST_FEW) -> list[tuple[MethodResult, tuple[float, ...]]]:
    """The n methods with the lowest ATE, each with its colour (the same in every figure)."""
    colored = [(r, COLORS[k % len(COLORS)]) for k, r in enumerate(s.methods)]
    return sorted(colored, key=lambda rc: rc[0].se2.ate.rmse)[:n]


def _spans_little(values: list[float]) -> bool:
    """Positive values within a factor of 20: a linear axis reads better than a log one."""
    v = [x for x in values if x > 0 and np.isfinite(x)]
    return not v or max(v) / min(v) < 20


def all_methods_figure(s: SessionResult) -> bytes:
    fig, ax = plt.subplots(figsize=(9, 5.5))
    _arena(ax, s)
    for r, color in best_few(s):
        est = _anchored(r)
        ax.plot(est.x, est.y, "-", color=color, lw=1.0, label=r.name)
    # the view follows the ground truth: a method that drifts away leaves it (its own figure
    # and the error plots show how far)
    pad = 0.75
    ax.set_xlim(float(np.min(s.gt.x)) - pad, float(np.max(s.gt.x)) + pad)
    ax.set_ylim(float(np.min(s.gt.y)) - pad, float(np.max(s.gt.y)) + pad)
    ax.set_aspect("equal", adjustable="box")
    n = min(BEST_FEW, len(s.methods))
    ax.set_title(f"the {n} best of {len(s.methods)} methods (by ATE), anchored: {s.session_id}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return _png(fig)


def error_bars_figure(s: SessionResult) -> bytes:
    order = sorted(s.methods, key=lambda r: r.se2.ate.rmse)
    names = [r.name for r in order]
    mean = [r.origin.ate.mean * 100 for r in order]
    ate = [r.se2.ate.rmse * 100 for r in order]
    fig, ax = plt.subplots(figsize=(9, 4.5))
    x = np.arange(len(names))
    ax.bar(x - 0.2, mean, 0.4, label="mean position error, anchored (the paper's figure 8)")
    ax.bar(x + 0.2, ate, 0.4, label="ATE RMSE after SE(2) alignment")
    ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("cm")
    if not _spans_little(mean + ate):
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"position error per method, best first (best: {names[0] if names else '-'})")
    fig.tight_layout()
    return _png(fig)


def _gt_sigma_cm(s: SessionResult, t_ns: np.ndarray) -> np.ndarray | None:
    """The ground truth's own 1-sigma position uncertainty at ``t_ns`` (overhead camera only)."""
    if s.groundtruth is None:
        return None
    tr = s.groundtruth.track
    ok = np.isfinite(tr.sigma_xy)
    if not ok.any():
        return None
    return np.interp(t_ns, tr.t_ns[ok], tr.sigma_xy[ok]) * 100


def error_over_figure(s: SessionResult) -> bytes:
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
    peaks = []
    for r, color in best_few(s):
        a = r.origin.association
        est = r.origin.transform.apply(a.est)
        err = np.hypot(est.x - a.gt.x, est.y - a.gt.y) * 100
        t = (a.gt.t_ns - a.gt.t_ns[0]) / 1e9
        dist = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(a.gt.x), np.diff(a.gt.y)))])
        a1.plot(t, err, color=color, lw=1.0, label=r.name)
        a2.plot(dist, err, color=color, lw=1.0, label=r.name)
        peaks.append(float(err.max()) if len(err) else 0.0)
    t_gt = (s.gt.t_ns - s.gt.t_ns[0]) / 1e9
    sigma = _gt_sigma_cm(s, s.gt.t_ns)
    if sigma is not None:  # errors inside the band are within the ground truth's own noise
        a1.fill_between(t_gt, 0, sigma, color="0.6", alpha=0.5, label="ground truth 1σ")
    for ax, xl in ((a1, "time (s)"), (a2, "distance travelled (m)")):
        ax.set_xlabel(xl)
        ax.set_ylabel("position error, anchored (cm)")
        if not _spans_little(peaks):
            ax.set_yscale("symlog", linthresh=1.0)
            ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.grid(alpha=0.3)
    a1.legend(fontsize=7)
    a1.set_title(f"error over time (the {len(peaks)} best)")
    a2.set_title("error over distance travelled")
    fig.tight_layout()
    return _png(fig)


def pose_over_time_figure(s: SessionResult) -> bytes:
    """x, y and heading against time, and the heading error: the best few and the truth."""
    fig, axes = plt.subplots(4, 1, figsize=(11, 9), sharex=True)
    t0 = s.gt.t_ns[0]
    t_gt = (s.gt.t_ns - t0) / 1e9
    sigma = _gt_sigma_cm(s, s.gt.t_ns)
    gt_th = np.degrees(np.unwrap(s.gt.theta))
    for ax, v, label in ((axes[0], s.gt.x, "x (m)"), (axes[1], s.gt.y, "y (m)")):
        ax.plot(t_gt, v, "k-", lw=1.6, label="ground truth")
        if sigma is not None:
            ax.fill_between(t_gt, v - sigma / 100, v + sigma / 100, color="0.5", alpha=0.4)
        ax.set_ylabel(label)
    axes[2].plot(t_gt, gt_th, "k-", lw=1.6, label="ground truth")
    axes[2].set_ylabel("heading (°)")
    for r, color in best_few(s):
        est = _anchored(r)
        t = (est.t_ns - t0) / 1e9
        axes[0].plot(t, est.x, color=color, lw=1.0, label=r.name)
        axes[1].plot(t, est.y, color=color, lw=1.0, label=r.name)
        axes[2].plot(t, np.degrees(np.unwrap(est.theta)), color=color, lw=1.0, label=r.name)
        a = r.origin.association
        d = np.angle(np.exp(1j * (r.origin.transform.apply(a.est).theta - a.gt.theta)))
        axes[3].plot((a.gt.t_ns - t0) / 1e9, np.degrees(d), color=color, lw=1.0, label=r.name)
    axes[3].set_ylabel("heading error (°)")
    axes[3].axhline(0, color="k", lw=0.6)
    axes[3].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    band = " (grey: the ground truth's 1σ)" if sigma is not None else ""
    axes[0].set_title(f"pose against time, anchored, the {BEST_FEW} best{band}")
    fig.tight_layout()
    return _png(fig)


def rpe_figure(s: SessionResult) -> bytes:
    """The distribution of each method's relative pose errors (translation), best first."""
    order = [
        r for r in sorted(s.methods, key=lambda r: r.se2.ate.rmse) if len(r.se2.rpe.translation)
    ]
    fig, ax = plt.subplots(figsize=(9, 4.5))
    if order:
        data = [r.se2.rpe.translation * 100 for r in order]
        ax.boxplot(data, showfliers=True, flierprops={"markersize": 3})
        ax.set_xticks(
            np.arange(1, len(order) + 1),
            [r.name for r in order],
            rotation=30,
            ha="right",
            fontsize=8,
        )
        peaks = [float(np.median(d)) for d in data]
        if not _spans_little(peaks):
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    delta = order[0].se2.rpe_delta if order else 0.0
    unit = order[0].se2.rpe_unit if order else "m"
    ax.set_ylabel("RPE translation (cm)")
    ax.set_title(f"relative pose error per {delta:g} {unit} (distribution; boxes: quartiles)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _png(fig)
