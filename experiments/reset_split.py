"""Ours against another TRAC, split at the other's first update that ends with S <= 0, seed by seed.

    python experiments/reset_split.py results/control/LunarLander-v3 --ours trac --other trac_official

The authors' package recovers its displacement from the weights, (theta - theta_ref) / (S + eps), so
once S <= 0 puts the weights on theta_ref it has none left, and if S rises again it starts over from
the initial weights; ours keeps its base iterate. This asks whether a lead of one over the other sits
after that event: per seed (the two runs of a seed share initial weights and shifts), the cumulative
rewards, the other's share of updates ending at S <= 0 and its first such update, and the mean return
per update of other minus ours before that update and from it to the end. Below the table: paired
t-tests (scipy.stats.ttest_1samp on the per-seed differences) of those two over the seeds where the
event happens, of the cumulative rewards over the seeds where it never does, and Spearman's rank
correlation between the other's share of steps at S = 0 (its scale_clips; updates where it has none)
and ours minus the other's cumulative reward. Runs are found as aggregate.py finds them. Post hoc by
design: the split is chosen after seeing the runs, so its p-values are uncorrected and exploratory.
"""

import argparse

import numpy as np
from scipy import stats

from aggregate import carried_returns, group_runs, load_runs, markdown_table, ordered_envs, protocol_clash, scale_stats
from sweep import fail, parse_seeds


def first_update_at_zero(run) -> int:
    """The first update whose S at its end is <= 0, or None."""
    return next((row["update"] for row in run.rows if row.get("scale") is not None and row["scale"] <= 0), None)


def seed_rows(ours: dict, other: dict, scale: float) -> list:
    """One dict per seed both methods have: cumulative rewards / scale, the other's S at 0, and other minus ours
    in mean return per update before its first update at S <= 0 and from it on (None where it does not apply)."""
    rows = []
    for seed in sorted(set(ours) & set(other)):
        mine, theirs = carried_returns(ours[seed].rows), carried_returns(other[seed].rows)
        zero = scale_stats(other[seed])
        first = first_update_at_zero(other[seed])
        cut = None if first is None else first - 1  # the updates before it, 0-based
        rows.append(
            {
                "seed": seed,
                "ours": mine.sum() / scale,
                "other": theirs.sum() / scale,
                "difference": (mine.sum() - theirs.sum()) / scale,
                "share_at_zero": zero["clipped_share"] if zero["clipped_share"] is not None else zero["zero_share"],
                "updates_at_zero": zero["zero_share"],
                "first": first,
                "before": None if not cut else float(theirs[:cut].mean() - mine[:cut].mean()),
                "after": None if cut is None else float(theirs[cut:].mean() - mine[cut:].mean()),
            }
        )
    return rows


def paired(values: list, decimals: int) -> str:
    """'mean [95% CI], p, ahead at k of n' of per-seed differences; – below two."""
    if len(values) < 2:
        return "–"
    test = stats.ttest_1samp(values, 0.0)
    low, high = test.confidence_interval(0.95)
    interval = f"{np.mean(values):+.{decimals}f} [{low:+.{decimals}f}, {high:+.{decimals}f}]"
    return f"{interval}, p {test.pvalue:.2g}, above 0 at {sum(v > 0 for v in values)} of {len(values)}"


def report(env: str, rows: list, ours: str, other: str, scale: float, decimals: int) -> str:
    header = [
        "seed",
        ours,
        other,
        f"{ours} - {other}",
        f"{other}: % of updates ending at S <= 0",
        "its first such update",
        f"{other} - {ours}, return per update: before it",
        "from it on",
    ]

    def number(value, digits=decimals):
        return "–" if value is None else f"{value:.{digits}f}"

    table = [
        [
            str(r["seed"]),
            number(r["ours"]),
            number(r["other"]),
            f"{r['difference']:+.{decimals}f}",
            number(100 * r["updates_at_zero"], 2),
            "–" if r["first"] is None else str(r["first"]),
            number(r["before"], 1),
            number(r["after"], 1),
        ]
        for r in rows
    ]
    touched = [r for r in rows if r["first"] is not None]
    never = [r for r in rows if r["first"] is None]
    shares = [r["share_at_zero"] for r in rows]
    rho = stats.spearmanr(shares, [r["difference"] for r in rows]) if len(rows) > 2 and len(set(shares)) > 1 else None
    lines = [
        f"### {env}: {ours} against {other}, split at {other}'s first update ending with S <= 0 "
        f"(cumulative rewards divided by {scale:g})",
        "",
        markdown_table(header, table),
        "",
        f"- {other} - {ours}, mean return per update from {other}'s first update at S <= 0 to the end, over the "
        f"{len(touched)} seeds where it happens: {paired([r['after'] for r in touched], 1)}",
        f"- the same before that update: {paired([r['before'] for r in touched if r['before'] is not None], 1)}",
        f"- {ours} - {other}, cumulative reward, over the {len(never)} seeds where {other}'s S never ends an update "
        f"at or below 0: {paired([r['difference'] for r in never], decimals)}",
        f"- Spearman's rho between {other}'s share of steps at S = 0 and {ours} - {other}, over {len(rows)} seeds: "
        + ("–" if rho is None else f"{rho.statistic:.2f} (p {rho.pvalue:.2g})"),
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", help="folders searched recursively for run dirs")
    parser.add_argument("--ours", default="trac", help="the method that keeps its base iterate")
    parser.add_argument("--other", default="trac_official", help="the method split at its first S <= 0")
    parser.add_argument("--seeds", help="only these seeds, e.g. 1-20")
    parser.add_argument("--scale", type=float, default=1000.0, help="divide cumulative rewards by this")
    parser.add_argument("--decimals", type=int, default=0, help="decimals of cumulative rewards")
    args = parser.parse_args()
    if args.scale <= 0 or args.decimals < 0:
        fail("--scale must be positive and --decimals at least 0")
    seeds = parse_seeds(args.seeds) if args.seeds else None
    runs = [run for run in load_runs(args.roots) if seeds is None or run.seed in seeds]
    groups = group_runs(runs)
    sections = []
    for env in ordered_envs(runs):
        ours = {run.seed: run for run in groups.get((env, args.ours), [])}
        other = {run.seed: run for run in groups.get((env, args.other), [])}
        if not set(ours) & set(other):
            continue
        if any(scale_stats(run) is None for run in other.values()):
            fail(f"{env}: {args.other}'s runs log no scale S")
        differ = protocol_clash(ours.values(), other.values())
        if differ:
            fail(f"{env}: the runs of {args.ours} and {args.other} differ in {differ}: they cannot be compared")
        sections.append(report(env, seed_rows(ours, other, args.scale), args.ours, args.other, args.scale, args.decimals))
    if not sections:
        fail(f"no env has runs of both {args.ours} and {args.other} at a common seed")
    print("\n\n".join(sections))


if __name__ == "__main__":
    main()
