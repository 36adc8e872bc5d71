"""Plot mean episode return per update (band: standard error over seeds), one line per method and one
panel per env, with the task boundaries; and TRAC's scale S over time in a second figure.

    python experiments/plot.py runs/sweep --out plots --smooth 10

Writes <out>/returns.png and, when some run logged a scale, <out>/scale.png. Runs are found and
grouped as aggregate.py does. An update with no finished episode carries the last return, as the
metric does; each run is smoothed (trailing moving average) before the mean over seeds.
"""

import argparse
import math
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from aggregate import carried_returns, group_runs, keep_methods, load_runs, ordered_envs, ordered_methods  # noqa: E402
from sweep import parse_method_specs  # noqa: E402


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    # Trailing, so a task's first updates are not averaged with the next task's.
    sums = np.concatenate([[0.0], np.cumsum(values)])
    ends = np.arange(1, len(values) + 1)
    starts = np.maximum(ends - window, 0)
    return (sums[ends] - sums[starts]) / (ends - starts)


def mean_and_se(curves: list) -> tuple:
    """Mean and standard error per update over the curves that have it (lengths and NaNs may differ)."""
    padded = np.full((len(curves), max(len(c) for c in curves)), np.nan)
    for i, curve in enumerate(curves):
        padded[i, : len(curve)] = curve
    count = np.sum(~np.isnan(padded), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nansum(padded, axis=0) / count
        squares = np.nansum((padded - mean) ** 2, axis=0)
        se = np.where(count > 1, np.sqrt(squares / np.maximum(count - 1, 1) / count), 0.0)
    return mean, se


def draw_task_boundaries(ax, groups: dict, env: str, methods: list) -> None:
    rows = max((run.rows for m in methods if (env, m) in groups for run in groups[(env, m)]), key=len)
    for previous, row in zip(rows, rows[1:]):
        if row["task"] != previous["task"]:
            ax.axvline(row["update"] - 0.5, color="grey", linewidth=0.6, linestyle=":")


def panels(num_envs: int, title: str):
    columns = min(3, num_envs)
    rows = math.ceil(num_envs / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(5.5 * columns, 3.8 * rows), squeeze=False)
    for ax in axes.flat[num_envs:]:
        ax.set_visible(False)
    figure.suptitle(title, fontsize="medium")
    return figure, list(axes.flat)


def plot_returns(groups: dict, envs: list, methods: list, smooth: int, path: str) -> None:
    figure, axes = panels(len(envs), f"Episode return, mean ± SE over seeds ({smooth}-update average)")
    for ax, env in zip(axes, envs):
        for method in [m for m in methods if (env, m) in groups]:
            runs = groups[(env, method)]
            mean, se = mean_and_se([moving_average(carried_returns(run.rows), smooth) for run in runs])
            updates = np.arange(1, len(mean) + 1)
            (line,) = ax.plot(updates, mean, label=f"{method} (n={len(runs)})", linewidth=1.2)
            ax.fill_between(updates, mean - se, mean + se, color=line.get_color(), alpha=0.25, linewidth=0)
        draw_task_boundaries(ax, groups, env, methods)
        ax.set(title=env, xlabel="update", ylabel="episode return")
        ax.legend(fontsize="small")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_scale(groups: dict, envs: list, methods: list, path: str) -> bool:
    """S per update, mean over seeds; False (and no file) when no run logged S."""
    figure, axes = panels(len(envs), "TRAC's scale S, mean over seeds (S <= 0 not shown)")
    plotted = False
    for ax, env in zip(axes, envs):
        for method in [m for m in methods if (env, m) in groups]:
            runs = groups[(env, method)]
            curves = [np.array([np.nan if row.get("scale") is None else row["scale"] for row in run.rows], dtype=float)
                      for run in runs]
            if all(np.isnan(c).all() for c in curves):
                continue
            mean, _ = mean_and_se(curves)  # NaN where no seed has S yet (warm start)
            with np.errstate(invalid="ignore"):
                positive = np.where(mean > 0, mean, np.nan)
            ax.plot(np.arange(1, len(mean) + 1), positive, label=f"{method} (n={len(runs)})")
            plotted = True
        if ax.lines:
            draw_task_boundaries(ax, groups, env, methods)
            ax.set_yscale("log")
            ax.legend(fontsize="small")
        ax.set(title=env, xlabel="update", ylabel="S")
    if plotted:
        figure.tight_layout()
        figure.savefig(path, dpi=110)
    plt.close(figure)
    return plotted


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", help="folders searched recursively for run dirs")
    parser.add_argument("--out", default="plots", help="folder for returns.png and scale.png")
    parser.add_argument("--smooth", type=int, default=10, help="moving-average window in updates (1: none)")
    parser.add_argument("--include-incomplete", action="store_true", help="plot runs that did not complete too")
    parser.add_argument("--method", action="append", default=[], metavar="NAME=FLAGS",
                        help="a custom method of the sweep, to name its runs (repeatable)")
    parser.add_argument("--methods", help="only these methods, in this order: adam,trac,l2init-5,...")
    args = parser.parse_args()
    if args.smooth < 1:
        sys.exit(f"error: --smooth must be at least 1, got {args.smooth}")
    _, custom = parse_method_specs(args.method)
    runs = [run for run in load_runs(args.roots, args.include_incomplete, custom) if run.rows]
    if not runs:
        sys.exit("error: no runs to plot under " + ", ".join(args.roots))
    runs, methods = keep_methods(runs, args.methods) if args.methods else (runs, ordered_methods(runs))
    groups, envs = group_runs(runs), ordered_envs(runs)
    os.makedirs(args.out, exist_ok=True)
    plot_returns(groups, envs, methods, args.smooth, os.path.join(args.out, "returns.png"))
    print(f"wrote {os.path.join(args.out, 'returns.png')}")
    if plot_scale(groups, envs, methods, os.path.join(args.out, "scale.png")):
        print(f"wrote {os.path.join(args.out, 'scale.png')}")
    else:
        print("no run logged a scale (no trac runs): no scale.png")


if __name__ == "__main__":
    main()
