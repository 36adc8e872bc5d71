"""Plot mean episode return per update (band: standard error over seeds), one line per method and one
panel per env, with the tasks labelled; TRAC's scale S over time; and, with --bars, a bar chart of
each method's score per env.

    python experiments/plot.py runs/sweep --out plots --smooth 10 [--methods adam,trac] [--name adam-trac]
    python experiments/plot.py runs/sweep --out plots --bars normalized --methods trac,mechanic
    python experiments/plot.py runs/sweep --out plots --metric dormant_fraction --metric grad_norm

Writes <out>/<name>returns.png and, when some run logged a scale, <out>/<name>scale.png, and for each
--metric FIELD (any numeric field of the metrics rows) <out>/<name>metric-FIELD.png; with --bars,
<out>/<name>bars.png only. Runs are found and grouped as aggregate.py does. An update with
no finished episode carries the last return, as the metric does; each run is smoothed (trailing
moving average) before the mean over seeds. A method of sweep.py's table has the same colour in
every figure; no two methods of one figure share a colour, except in a bar chart, where a swept
method's bars (adamw at each weight decay) share the family's colour and are told apart by the value
under each bar. The legend's and the bars' "n=" is the number of seeds.
"""

import argparse
import math
import os
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from aggregate import (  # noqa: E402
    carried_returns,
    check_metrics,
    cumulative_reward,
    group_runs,
    keep_methods,
    load_runs,
    metric_values,
    normalized_scores,
    ordered_envs,
    ordered_methods,
)
from sweep import METHOD_PARAMETERS, METHODS, fail, parse_method_specs, swept_parameter, writable_folder  # noqa: E402

# A table method has one colour in every figure: its place in the table picks it from a qualitative
# palette (trac_layernorm black, not a pale trac blue that its band would hide). The table must stay
# shorter than the palette, so that no two table methods share one.
PALETTE = (
    [plt.get_cmap("tab20")(i) for i in (6, 0, 4, 2, 8, 10, 12, 14, 16, 18)]
    + [(0.0, 0.0, 0.0, 1.0)]
    + [plt.get_cmap("tab20")(i) for i in (3, 5, 7, 9, 11, 13, 15, 17, 19, 1)]
    + [plt.get_cmap("Dark2")(i) for i in (0, 3, 5, 6)]
)
# For the other methods of a figure when the palette's free colours run out (an l2init or adamw sweep).
SPARE_COLOURS = [plt.get_cmap(name)(i) for name in ("tab20b", "tab20c") for i in range(20)]


def method_colours(methods: list) -> dict:
    """{method: colour} for one figure, no colour twice. A table method gets its own palette colour;
    the others (l2init-5, adamw-0.1, custom ones), in name order, the palette colours that no table
    method owns, then those of the table methods absent from this figure, then spare ones, then
    evenly spaced hues."""
    table = list(METHODS)
    colours = {m: PALETTE[table.index(m)] for m in methods if m in table}
    others = sorted(m for m in methods if m not in table)
    free = [c for i, c in enumerate(PALETTE) if i >= len(table)]
    free += [PALETTE[i] for i, m in enumerate(table) if i < len(PALETTE) and m not in colours]
    free += SPARE_COLOURS
    free += [plt.get_cmap("hsv")(i / max(1, len(others))) for i in range(max(0, len(others) - len(free)))]
    colours.update(zip(others, free))
    return colours


def method_colour(method: str, methods: list):
    """A method's colour in a figure of these methods (a table method: the same in every figure)."""
    table = list(METHODS)
    return PALETTE[table.index(method)] if method in table else method_colours(methods)[method]


SWEPT_NAMES = {"weight_decay": "wd", "l2_init_coef": "λ", "learning_rate": "lr"}


def swept_setting(method: str):
    """(table method, "wd=0.1") for a run of a method with a swept parameter (adamw, adamw-0.1,
    l2init-5; the bare name is the sweep's default value), else None. In a bar chart a sweep's bars
    share the family's colour and are labelled by their value."""
    family, _, written = method.partition("-")
    arg = swept_parameter(family)
    if arg is None:
        return None
    try:
        value = float(written) if written else METHOD_PARAMETERS[arg]
    except ValueError:
        return None
    if value is None:  # a parameter without a default always names its value
        return None
    return family, f"{SWEPT_NAMES.get(arg, arg)}={value:g}"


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
    """Dotted lines where a task starts, and the tasks' numbers along the top."""
    rows = max((run.rows for m in methods if (env, m) in groups for run in groups[(env, m)]), key=len)
    starts = [rows[0]["update"]] + [row["update"] for previous, row in zip(rows, rows[1:]) if row["task"] != previous["task"]]
    for start in starts[1:]:
        ax.axvline(start - 0.5, color="grey", linewidth=0.6, linestyle=":")
    ends = starts[1:] + [rows[-1]["update"] + 1]
    top = ax.secondary_xaxis("top")
    top.set_xticks(
        [(a + b) / 2 for a, b in zip(starts, ends)], [f"task {i + 1}" for i in range(len(starts))], fontsize="x-small"
    )
    top.tick_params(length=0)


def panels(num_envs: int, title: str, width: float = 5.5):
    columns = min(3, num_envs)
    rows = math.ceil(num_envs / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(width * columns, 3.8 * rows), squeeze=False)
    for ax in axes.flat[num_envs:]:
        ax.set_visible(False)
    figure.suptitle(title, fontsize="medium")
    return figure, list(axes.flat)


def seeds_label(method: str, groups: dict, envs: list) -> str:
    """ "trac (n=3)", or "trac (n=3/2/–)" left to right over the panels when the seed counts differ."""
    counts = [str(len(groups[(env, method)])) if (env, method) in groups else "–" for env in envs]
    return f"{method} (n={counts[0] if len(set(counts)) == 1 else '/'.join(counts)})"


LEGEND_TITLE = "n = seeds (per panel, left to right, where they differ)"


def save_with_legend(figure, axes: list, envs: list, methods: list, groups: dict, path: str) -> None:
    """One legend for the figure, below the panels, so that no panel's curves hide behind it (a method
    has one colour in every panel)."""
    lines = {line.get_label(): line for ax in axes for line in ax.get_lines()}  # each line is labelled by its method
    shown = [method for method in methods if method in lines]
    handles, labels = [lines[method] for method in shown], [seeds_label(method, groups, envs) for method in shown]
    # as many columns as fit the figure's width: about 0.075 inch a character of small text, plus the line's handle
    label_width = 0.075 * max(map(len, labels), default=1) + 0.6
    columns = max(1, min(len(labels), 6, int(figure.get_figwidth() // label_width)))
    legend_rows = math.ceil(len(labels) / columns) + 1  # and the title's
    figure.legend(
        handles,
        labels,
        loc="lower center",
        ncol=columns,
        fontsize="small",
        frameon=False,
        title=LEGEND_TITLE,
        title_fontsize="small",
    )
    # Keep the legend's strip free: about 0.25 inch a row of small text plus a margin, as a fraction of the height.
    figure.tight_layout(rect=(0, (0.25 * legend_rows + 0.1) / figure.get_figheight(), 1, 1))
    figure.savefig(path, dpi=110)


def plot_returns(groups: dict, envs: list, methods: list, smooth: int, path: str) -> None:
    figure, axes = panels(len(envs), f"Episode return, mean ± SE over seeds ({smooth}-update average)")
    for ax, env in zip(axes, envs):
        for method in [m for m in methods if (env, m) in groups]:
            runs = groups[(env, method)]
            mean, se = mean_and_se([moving_average(carried_returns(run.rows), smooth) for run in runs])
            updates = np.arange(1, len(mean) + 1)
            colour = method_colour(method, methods)
            ax.plot(updates, mean, label=method, linewidth=1.2, color=colour)
            ax.fill_between(updates, mean - se, mean + se, color=colour, alpha=0.25, linewidth=0)
        draw_task_boundaries(ax, groups, env, methods)
        ax.set(title=env, xlabel="update", ylabel="episode return")
    save_with_legend(figure, axes, envs, methods, groups, path)
    plt.close(figure)


def plot_scale(groups: dict, envs: list, methods: list, path: str) -> bool:
    """S per update, mean over seeds; False (and no file) when no run logged S."""
    figure, axes = panels(len(envs), "TRAC's scale S, mean over seeds (S <= 0 not shown)")
    plotted = False
    for ax, env in zip(axes, envs):
        for method in [m for m in methods if (env, m) in groups]:
            runs = groups[(env, method)]
            curves = [
                np.array([np.nan if row.get("scale") is None else row["scale"] for row in run.rows], dtype=float)
                for run in runs
            ]
            if all(np.isnan(c).all() for c in curves):
                continue
            mean, _ = mean_and_se(curves)  # NaN where no seed has S yet (warm start)
            with np.errstate(invalid="ignore"):
                positive = np.where(mean > 0, mean, np.nan)
            ax.plot(np.arange(1, len(mean) + 1), positive, label=method, color=method_colour(method, methods))
            plotted = True
        if ax.lines:
            draw_task_boundaries(ax, groups, env, methods)
            ax.set_yscale("log")
        ax.set(title=env, xlabel="update", ylabel="S")
    if plotted:
        save_with_legend(figure, axes, envs, methods, groups, path)
    plt.close(figure)
    return plotted


def plot_metric(groups: dict, envs: list, methods: list, metric: str, path: str) -> None:
    """A field of the metrics rows per update (dormant_fraction, grad_norm, ...), mean ± SE over the seeds that hold it,
    not smoothed; a method none of whose runs holds it has no line, and the legend's n counts the runs that hold it."""
    figure, axes = panels(len(envs), f"{metric} per update, mean ± SE over seeds")
    holding = {}  # {(env, method): the curves of its runs that hold the field}
    for key, runs in groups.items():
        curves = [curve for curve in (metric_values(run, metric) for run in runs) if not np.isnan(curve).all()]
        if curves:
            holding[key] = curves
    for ax, env in zip(axes, envs):
        for method in [m for m in methods if (env, m) in holding]:
            curves = holding[(env, method)]
            mean, se = mean_and_se(curves)  # NaN where no seed holds it
            updates = np.arange(1, len(mean) + 1)
            colour = method_colour(method, methods)
            ax.plot(updates, mean, label=method, linewidth=1.2, color=colour)
            ax.fill_between(updates, mean - se, mean + se, color=colour, alpha=0.25, linewidth=0)
        if ax.lines:
            draw_task_boundaries(ax, groups, env, methods)
        ax.set(title=env, xlabel="update", ylabel=metric)
    save_with_legend(figure, axes, envs, methods, holding, path)
    plt.close(figure)


def plot_bars(groups: dict, envs: list, methods: list, score: str, path: str) -> None:
    """One bar per method and env: the mean over seeds of the cumulative reward or of the mean
    normalized reward (aggregate.py --normalized), with the standard error as error bar."""
    # Wider panels for a sweep's many bars, so that their labels do not overlap.
    figure, axes = panels(
        len(envs),
        ("Mean normalized reward" if score == "normalized" else "Cumulative reward") + ", mean ± SE over seeds (n = seeds)",
        width=max(5.5, 0.6 * len(methods)),
    )
    for ax, env in zip(axes, envs):
        present = [m for m in methods if (env, m) in groups]
        if score == "normalized":
            _, values = normalized_scores(groups, env, present)
        else:
            values = {m: [cumulative_reward(run.rows) for run in groups[(env, m)]] for m in present}
        means = [np.mean(values[m]) for m in present]
        errors = [np.std(values[m], ddof=1) / math.sqrt(len(values[m])) if len(values[m]) > 1 else 0 for m in present]
        settings = {m: swept_setting(m) for m in present}
        colours = [method_colour(settings[m][0] if settings[m] else m, methods) for m in present]
        ax.bar(range(len(present)), means, yerr=errors, capsize=3, color=colours)
        slanted = len(present) > 4
        labels = [f"{settings[m][1] if settings[m] else m}{' ' if slanted else chr(10)}(n={len(values[m])})" for m in present]
        ax.set_xticks(
            range(len(present)),
            labels,
            fontsize="small",
            rotation=45 if slanted else 0,
            ha="right" if slanted else "center",
            rotation_mode="anchor",
        )
        ax.set(title=env, ylabel="normalized reward" if score == "normalized" else "cumulative reward")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


DEFAULT_OUT = "plots"


def check_figure_path(path: str) -> None:
    """Refuse, in one line, to write a figure over anything but a figure that matplotlib wrote (a PNG whose header says
    so): a folder, or a file that another tool or a person made."""
    if os.path.isdir(path):
        fail(f"{path} is a folder, where the figure would go")
    if os.path.lexists(path):
        try:
            with open(path, "rb") as f:
                head = f.read(256)
        except OSError as error:
            fail(f"{path}: cannot read it ({error.strerror or error})")
        if not head.startswith(b"\x89PNG") or b"Matplotlib" not in head:
            fail(f"{path} exists and is not a figure that matplotlib wrote: it is left as it is; pick another --out or --name")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", help="folders searched recursively for run dirs")
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"folder for the figures (default {DEFAULT_OUT}, ignored by git)")
    parser.add_argument("--smooth", type=int, default=10, help="moving-average window in updates (1: none)")
    parser.add_argument("--include-incomplete", action="store_true", help="plot runs that did not complete too")
    parser.add_argument(
        "--method",
        action="append",
        default=[],
        metavar="NAME=FLAGS",
        help="a custom method of the sweep, to name its runs (repeatable)",
    )
    parser.add_argument("--methods", help="only these methods, in this order: adam,trac,l2init-5,...")
    parser.add_argument("--name", default="", help="prefix of the files' names, for one figure per claim")
    parser.add_argument("--bars", choices=("cumulative", "normalized"), help="a bar chart of this score instead")
    parser.add_argument(
        "--metric",
        action="append",
        default=[],
        metavar="FIELD",
        help="also draw this per-update field of metrics.jsonl (dormant_fraction, grad_norm, ...: any numeric one) in "
        "metric-FIELD.png (repeatable)",
    )
    args = parser.parse_args()
    if args.smooth < 1:
        fail(f"--smooth must be at least 1, got {args.smooth}")
    if args.metric and args.bars:
        fail("--metric draws a field per update; it cannot go with --bars")
    metrics = list(dict.fromkeys(args.metric))
    for metric in metrics:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", metric):
            fail(f"--metric {metric!r}: a field named by letters, digits, '_', '.' and '-' only (it names the figure's file)")
    prefix = f"{args.name}-" if args.name else ""
    figures = ("bars.png",) if args.bars else ("returns.png", "scale.png", *(f"metric-{metric}.png" for metric in metrics))
    for name in figures:
        check_figure_path(os.path.join(args.out, prefix + name))
    _, custom = parse_method_specs(args.method)
    runs = [run for run in load_runs(args.roots, args.include_incomplete, custom) if run.rows]
    if not runs:
        fail("no runs to plot under " + ", ".join(args.roots))
    runs, methods = keep_methods(runs, args.methods) if args.methods else (runs, ordered_methods(runs))
    check_metrics(runs, metrics)
    groups, envs = group_runs(runs), ordered_envs(runs)
    writable_folder(args.out, "--out")
    if args.bars:
        plot_bars(groups, envs, methods, args.bars, os.path.join(args.out, prefix + "bars.png"))
        print(f"wrote {os.path.join(args.out, prefix + 'bars.png')}")
        return
    plot_returns(groups, envs, methods, args.smooth, os.path.join(args.out, prefix + "returns.png"))
    print(f"wrote {os.path.join(args.out, prefix + 'returns.png')}")
    if plot_scale(groups, envs, methods, os.path.join(args.out, prefix + "scale.png")):
        print(f"wrote {os.path.join(args.out, prefix + 'scale.png')}")
    else:
        print(f"no run logged a scale (no trac runs): no {prefix}scale.png")
    for metric in metrics:
        plot_metric(groups, envs, methods, metric, os.path.join(args.out, f"{prefix}metric-{metric}.png"))
        print(f"wrote {os.path.join(args.out, f'{prefix}metric-{metric}.png')}")


if __name__ == "__main__":
    main()
