"""PNG figures like the paper's Figs. 2-9 from the time series of one or more runs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hil.logs.runlog import RunLog

_POSE_NAMES = ("X (m)", "Y (m)", "Z (m)", "alpha (rad)", "beta (rad)", "gamma (rad)")
_STYLES = ("-", "--", "-.", ":")


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _grid(title: str, rows: int = 2, cols: int = 3):  # type: ignore[no-untyped-def]
    plt = _pyplot()
    fig, axes = plt.subplots(rows, cols, figsize=(12, 6.5), sharex=True)
    fig.suptitle(title)
    return plt, fig, axes.ravel()


def _save(plt, fig, path: Path) -> Path:  # type: ignore[no-untyped-def]
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_figures(runs: Mapping[str, RunLog], out_dir: Path) -> list[Path]:
    """Figs. 2-8 (and Fig. 9 when a run carries A-S estimates); returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(runs)
    first = runs[names[0]]
    written: list[Path] = []

    def per_channel(
        fname: str, title: str, series: str, labels: Sequence[str], desired: str | None = None
    ) -> None:
        plt, fig, axes = _grid(title)
        for j, ax in enumerate(axes):
            if desired is not None:
                ax.plot(first.t_s, getattr(first, desired)[:, j], "k:", label="desired")
            for k, n in enumerate(names):
                ax.plot(runs[n].t_s, getattr(runs[n], series)[:, j], _STYLES[k % 4], label=n)
            ax.set_title(labels[j])
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=8)
        for ax in axes[-3:]:
            ax.set_xlabel("t (s)")
        written.append(_save(plt, fig, out_dir / fname))

    legs = [f"leg {i}" for i in range(1, 7)]
    per_channel(
        "fig2_workspace_tracking.png",
        "Fig. 2: tracking in workspace",
        "pose",
        _POSE_NAMES,
        desired="pose_desired",
    )
    per_channel(
        "fig3_joint_tracking.png",
        "Fig. 3: tracking in joint space (q, m)",
        "q",
        legs,
        desired="q_desired",
    )
    for run in runs.values():
        run.derive_errors()
    plt, fig, axes = _grid("Fig. 4: attitude errors of the moving platform", 1, 3)
    for j, ax in enumerate(axes):
        for k, n in enumerate(names):
            ax.plot(runs[n].t_s, runs[n].pose_error[:, 3 + j], _STYLES[k % 4], label=n)
        ax.set_title(_POSE_NAMES[3 + j])
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("t (s)")
    axes[0].legend(fontsize=8)
    written.append(_save(plt, fig, out_dir / "fig4_attitude_errors.png"))
    per_channel("fig5_joint_errors.png", "Fig. 5: joint position errors dq (m)", "dq", legs)
    per_channel(
        "fig6_sync_errors.png",
        "Fig. 6: synchronization errors eps",
        "eps",
        [f"eps{i}" for i in range(1, 7)],
    )
    per_channel("fig7_forces.png", "Fig. 7: force of each leg (N)", "force", legs)

    for n in names:
        run = runs[n]
        if not run.gains:
            continue
        keys = list(run.gains)
        plt, fig, axes = _grid(f"Fig. 8: adaptive laws ({n})", 2, 2)
        for ax, key in zip(axes, keys[:4], strict=False):
            ax.plot(run.t_s, run.gains[key], label=legs)
            ax.set_title(key)
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=7, ncol=2)
        written.append(_save(plt, fig, out_dir / f"fig8_adaptive_laws_{n}.png"))
    for n in names:
        if runs[n].estimates is not None:
            written.append(write_estimates_figure(runs[n], n, out_dir / f"fig9_estimates_{n}.png"))
    return written


def write_estimates_figure(run: RunLog, name: str, path: Path) -> Path:
    """Fig. 9: a run's parameter estimates against the plant's true values."""
    if run.estimates is None:
        raise ValueError(f"run {name!r} carries no parameter estimates")
    plt = _pyplot()
    fig, axes = plt.subplots(1, run.estimates.shape[1], figsize=(12, 3.5))
    fig.suptitle(f"Fig. 9: parameter estimates ({name})")
    labels = run.estimate_labels or [f"theta{i}" for i in range(run.estimates.shape[1])]
    truth = run.estimate_truth
    for j, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(run.t_s, run.estimates[:, j], label="estimate")
        if truth is not None:
            ax.axhline(truth[j], color="k", ls=":", label="true")
        ax.set_title(labels[j])
        ax.set_xlabel("t (s)")
        ax.grid(True, alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=8)
    return _save(plt, fig, path)


def write_latency_histogram(
    histograms: Mapping[str, object], path: Path, *, title: str = "Cycle latency"
) -> Path:
    """One panel per :class:`hil.runs.rt_stats.Histogram` (counts per bin, log scale), with its
    p50, p99 and max marked."""
    plt = _pyplot()
    names = list(histograms)
    fig, axes = plt.subplots(len(names), 1, figsize=(10, 2.6 * len(names)), squeeze=False)
    fig.suptitle(title)
    for ax, name in zip(axes[:, 0], names, strict=True):
        hist = histograms[name]
        width, counts = hist.bins()  # type: ignore[attr-defined]
        summary = hist.summary()  # type: ignore[attr-defined]
        c = np.asarray(counts[:-1], dtype=float)
        top = int(np.nonzero(c)[0].max()) + 2 if c.any() else 10
        edges = np.arange(top) * width
        ax.bar(edges, c[:top], width=width, align="edge", color="tab:blue")
        for key, style in (("p50", "--"), ("p99", "-."), ("max", ":")):
            value = summary.get(key)
            if value is not None and np.isfinite(value):
                ax.axvline(value, color="k", linestyle=style, label=f"{key} {value:.0f} us")
        if counts[-1]:
            ax.text(0.99, 0.9, f"{counts[-1]} beyond the range", transform=ax.transAxes, ha="right")
        ax.set_yscale("log")
        ax.set_title(f"{name} (n = {summary.get('n', 0)})")
        ax.set_xlabel("us")
        ax.legend(fontsize=8)
        ax.grid(True, alpha=0.3)
    return _save(plt, fig, path)
