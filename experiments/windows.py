"""When a per-update field moves: for each env, method and field, the runs' means over each window of updates, then
their mean ± standard error over seeds (number of seeds), one table per env with a column per window.

    python experiments/windows.py results/control-diagnostics --methods adam,trac \\
        --metric entropy --metric distance_from_init --windows 1-10,11-50,51-200,201-2000

A run's window mean is its field's mean over the window's updates whose metrics row holds it as a number (nulls, as S
with Adam, left out), as `aggregate.py --metric --updates` computes it; a run with no such row there does not count in
the cell, which is "–" where no run of the method has one (a method that never logs the field has no row). Run dirs are
found, checked and grouped as aggregate.py does. Read it beside the figures of `plot.py --metric`: it gives the same
curves as numbers, coarse enough to say which field moves first.
"""

import argparse

from aggregate import (
    check_metrics,
    group_runs,
    keep_methods,
    load_runs,
    markdown_table,
    metric_cell,
    metric_means_by_seed,
    ordered_envs,
    ordered_methods,
    parse_updates,
)
from sweep import fail


def window_tables(runs: list, methods: list, metrics: list, windows: list) -> str:
    """A markdown table per env: a row per method and field, a column per (first, last) window of updates."""
    groups = group_runs(runs)
    by_window = {(metric, w): metric_means_by_seed(groups, metric, w) for metric in metrics for w in windows}
    out = []
    for env in ordered_envs(runs):
        rows = [
            [method, metric, *(metric_cell(list(by_window[(metric, w)].get((env, method), {}).values())) for w in windows)]
            for method in methods
            if (env, method) in groups
            for metric in metrics
        ]
        rows = [row for row in rows if any(cell != "–" for cell in row[2:])]  # a field the method never logs: no row
        header = ["method", "field", *(f"updates {first}-{last}" for first, last in windows)]
        out += [f"### {env}", "", markdown_table(header, rows), ""]
    out.append(
        "Each cell: the runs' means of the field over the window's updates that hold it as a number, then mean ± "
        "standard error over those runs (number of seeds); – where no run of the method holds it there."
    )
    return "\n".join(out)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", help="folders searched recursively for run dirs")
    parser.add_argument("--methods", help="only these methods, in this order: adam,trac,...")
    parser.add_argument(
        "--metric",
        action="append",
        required=True,
        metavar="FIELD",
        help="a per-update field of metrics.jsonl (entropy, dormant_fraction, scale, ...: any numeric one; repeatable)",
    )
    parser.add_argument("--windows", required=True, help="comma-separated FIRST-LAST update windows, e.g. 1-50,51-200")
    args = parser.parse_args(argv)
    windows = [parse_updates(text.strip(), "--windows") for text in args.windows.split(",")]
    runs = load_runs(args.roots)
    if not runs:
        fail("no completed runs under " + ", ".join(args.roots))
    runs, methods = keep_methods(runs, args.methods) if args.methods else (runs, ordered_methods(runs))
    metrics = list(dict.fromkeys(args.metric))
    check_metrics(runs, metrics)
    print(window_tables(runs, methods, metrics, windows))


if __name__ == "__main__":
    main()
