"""A campaign's PNG plots: per varied axis, each controller's error distribution by the axis's
value (box plots of the cases' worst dq and eps, log scale), and a trip-rate heatmap over two
axes (one panel per controller)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis.plots import _pyplot, _save
from hil.sweep.campaign import Campaign
from hil.sweep.report import (
    GROUP_TITLES,
    _sorted_labels,
    axis_labels,
    complete,
    kept_groups,
    varied_axes,
    worst,
)

Row = Mapping[str, Any]


def _panels(count: int):  # type: ignore[no-untyped-def]
    plt = _pyplot()
    cols = min(3, count)
    rows = -(-count // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    flat = axes.ravel()
    for ax in flat[count:]:
        ax.set_visible(False)
    return plt, fig, flat


def distribution_figure(
    rows: Sequence[Row], controllers: Sequence[str], axis: str, group: str, path: Path
) -> Path:
    labels = axis_labels(rows, axis)
    values = _sorted_labels(list(labels.values()))
    plt, fig, panels = _panels(len(controllers))
    fig.suptitle(f"{GROUP_TITLES[group]} by {axis} (cases that covered the trajectory)")
    for ax, name in zip(panels, controllers, strict=False):
        data = []
        for v in values:
            xs = [
                worst(r, group)
                for r in rows
                if r["controller"] == name and complete(r) and labels[r["case_id"]] == v
            ]
            data.append([x for x in xs if not math.isnan(x) and x > 0] or [math.nan])
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(range(1, len(values) + 1), values, rotation=30, fontsize=7)
        if any(not math.isnan(x) for d in data for x in d):
            ax.set_yscale("log")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(axis, fontsize=8)
        ax.grid(True, alpha=0.3)
    return _save(plt, fig, path)


def heatmap_figure(
    rows: Sequence[Row], controllers: Sequence[str], axes: tuple[str, str], path: Path
) -> Path:
    ax_x, ax_y = axes
    lx, ly = axis_labels(rows, ax_x), axis_labels(rows, ax_y)
    xs, ys = _sorted_labels(list(lx.values())), _sorted_labels(list(ly.values()))
    plt, fig, panels = _panels(len(controllers))
    fig.suptitle(f"trip rate (tripped or never active) over {ax_x} and {ax_y}")
    image = None
    for ax, name in zip(panels, controllers, strict=False):
        grid = np.full((len(ys), len(xs)), np.nan)
        for i, y in enumerate(ys):
            for j, x in enumerate(xs):
                mine = [
                    r
                    for r in rows
                    if r["controller"] == name
                    and lx[r["case_id"]] == x
                    and ly[r["case_id"]] == y
                    and r["status"] != "error"
                ]
                if mine:
                    grid[i, j] = sum(r["status"] != "ok" for r in mine) / len(mine)
        image = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="Reds", origin="lower", aspect="auto")
        for i in range(len(ys)):
            for j in range(len(xs)):
                if not np.isnan(grid[i, j]):
                    ax.text(j, i, f"{grid[i, j]:.0%}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(xs)), xs, rotation=30, fontsize=7)
        ax.set_yticks(range(len(ys)), ys, fontsize=7)
        ax.set_xlabel(ax_x, fontsize=8)
        ax.set_ylabel(ax_y, fontsize=8)
        ax.set_title(name, fontsize=9)
    if image is not None:
        fig.colorbar(image, ax=list(panels[: len(controllers)]), shrink=0.8)
        fig.set_layout_engine("none")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_plots(campaign: Campaign, rows: Sequence[Row], out_dir: Path) -> list[Path]:
    controllers = [c for c in campaign.controllers if any(r["controller"] == c for r in rows)]
    axes = varied_axes(rows)
    plot_dir = out_dir / "plots"
    plot_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for axis in axes:
        for group in [g for g in kept_groups(campaign) if g != "pose"]:
            files.append(
                distribution_figure(
                    rows, controllers, axis, group, plot_dir / f"{group}_by_{axis}.png"
                )
            )
    pair = campaign.heatmap or (tuple(axes[:2]) if len(axes) >= 2 else None)
    if pair is not None:
        files.append(
            heatmap_figure(rows, controllers, pair, plot_dir / f"trips_{pair[0]}_{pair[1]}.png")  # type: ignore[arg-type]
        )
    return files
