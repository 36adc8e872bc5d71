"""Print learning curves as a markdown table: the mean episode return in windows of env steps, a column per run.

    python experiments/curve.py results/minatar/pilot --every 50000

A run dir is found and checked as aggregate.py finds them (completed runs only, unless --include-incomplete). A
column is a run (env, method, seed); a row is a window of --every env steps, named by its last step; a cell is the
mean return of the episodes that ended in the window (each update's mean weighted by its episode count), - where none
did. A row past a run's end is left blank in its column.
"""

import argparse
import sys

from aggregate import load_runs


def window_means(rows: list, every: int) -> dict:
    """{window index: mean return of the episodes that ended in it}; window k holds global steps (k*every, (k+1)*every]."""
    sums, counts = {}, {}
    for row in rows:
        if row["episodes"]:
            window = (row["global_step"] - 1) // every
            sums[window] = sums.get(window, 0.0) + row["episode_return"] * row["episodes"]
            counts[window] = counts.get(window, 0) + row["episodes"]
    return {window: sums[window] / counts[window] for window in sums}


def table(runs: list, every: int, decimals: int) -> str:
    runs = sorted(runs, key=lambda run: (run.env, run.method, run.seed))
    means = [window_means(run.rows, every) for run in runs]
    last = [(run.rows[-1]["global_step"] - 1) // every if run.rows else -1 for run in runs]
    lines = ["| steps | " + " | ".join(f"{run.env} {run.method} {run.seed}" for run in runs) + " |"]
    lines.append("|---" * (len(runs) + 1) + "|")
    for window in range(max(last) + 1):
        cells = [
            "" if window > end else f"{mean[window]:.{decimals}f}" if window in mean else "-" for mean, end in zip(means, last)
        ]
        lines.append(f"| {(window + 1) * every} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", help="folders searched recursively for run dirs")
    parser.add_argument("--every", type=int, default=50_000, help="the window, in env steps (default 50000)")
    parser.add_argument("--decimals", type=int, default=1)
    parser.add_argument("--include-incomplete", action="store_true", help="show runs that did not complete too")
    args = parser.parse_args(argv)
    if args.every < 1 or args.decimals < 0:
        print(
            f"error: --every must be at least 1 and --decimals at least 0, got {args.every} and {args.decimals}",
            file=sys.stderr,
        )
        sys.exit(2)
    runs = load_runs(args.roots, include_incomplete=args.include_incomplete)
    if not runs:
        print(f"error: no run under {', '.join(args.roots)}", file=sys.stderr)
        sys.exit(2)
    print(table(runs, args.every, args.decimals))


if __name__ == "__main__":
    main()
