"""Is a game's return lower when the game comes back? Per method and game, paired by seed: the game's mean return in
its second task minus that in its first, for runs whose tasks name their game (MinAtar, Atari).

    python experiments/revisit.py results/minatar/minatar5 --methods adam,trac

A task's mean return is the one summary.json's task_mean_return holds: the mean over the task's updates in which an
episode ended of their episode_return. A row gives, over the seeds where the game has both tasks, the mean of each
visit, the mean difference with its 95% t interval and the seeds at which it is lower, and the two-sided p of a
one-sample t-test on the differences, raw and Holm-adjusted over the table's rows (the family: every method and game
printed). Run dirs are found and checked as aggregate.py finds them.
"""

import argparse

import numpy as np
from scipy import stats

from aggregate import holm, load_runs, task_mean_returns
from sweep import fail


def task_games_and_means(rows: list) -> list:
    """[(game, mean return or None)] per task, in task order, from a run's metrics rows."""
    games = {}
    for row in rows:
        games.setdefault(row["task"], row.get("game"))
    means = task_mean_returns(rows, max(games, default=-1) + 1)
    return [(games.get(task), mean) for task, mean in enumerate(means)]


def visits(runs: list) -> dict:
    """{(method, game): {seed: (first visit's mean, second visit's mean)}} over the games a run plays at least twice."""
    pairs = {}
    for run in runs:
        seen = {}
        for game, mean in task_games_and_means(run.rows):
            if game is not None and mean is not None:
                seen.setdefault(game, []).append(mean)
        for game, means in seen.items():
            if len(means) >= 2:
                pairs.setdefault((run.method, game), {})[run.seed] = (means[0], means[1])
    return pairs


def table(pairs: dict, methods: list, decimals: int) -> str:
    keys = sorted(pairs, key=lambda key: (methods.index(key[0]) if key[0] in methods else len(methods), key))
    rows, tested = [], []
    for method, game in keys:
        first, second = (np.array(values) for values in zip(*pairs[(method, game)].values()))
        difference, n = second - first, len(first)
        if n >= 2 and np.ptp(difference) > 0:
            test = stats.ttest_1samp(difference, 0.0)
            low, high = test.confidence_interval()
            interval, p = f"[{low:+.{decimals}f}, {high:+.{decimals}f}]", float(test.pvalue)
        else:
            interval, p = "", None
        row = [method, game, str(n), f"{first.mean():.{decimals}f}", f"{second.mean():.{decimals}f}"]
        row += [f"{difference.mean():+.{decimals}f} {interval}".strip(), f"{int((difference < 0).sum())} of {n}"]
        rows.append(row + [p])
        tested += [p] if p is not None else []
    adjusted = iter(holm(tested)) if tested else iter(())
    lines = ["| method | game | seeds | first visit | second visit | second - first [95%] | lower at | p | Holm |"]
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for *cells, p in rows:
        tail = ["-", "-"] if p is None else [f"{p:.3g}", f"{next(adjusted):.3g}"]
        lines.append("| " + " | ".join(cells + tail) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", help="folders searched recursively for run dirs")
    parser.add_argument("--methods", default="", help="comma-separated: keep these methods, in this order")
    parser.add_argument("--decimals", type=int, default=1)
    args = parser.parse_args(argv)
    if args.decimals < 0:
        fail(f"--decimals must be at least 0, got {args.decimals}")
    methods = [method.strip() for method in args.methods.split(",") if method.strip()]
    runs = [run for run in load_runs(args.roots) if not methods or run.method in methods]
    pairs = visits(runs)
    if not pairs:
        fail(f"no completed run under {', '.join(args.roots)} plays a game twice")
    print(table(pairs, methods, args.decimals))


if __name__ == "__main__":
    main()
