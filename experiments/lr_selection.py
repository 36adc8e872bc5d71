"""Adam's lr chosen without the runs it is scored on, against TRAC: four markdown tables.

    python experiments/lr_selection.py results/control [--scale 1000] [--decimals 0]

Adam's lr sweep is the runs of `adam` (the script's default lr) and `adam_lr-<lr>`; TRAC is `trac`.
Scores are cumulative rewards (aggregate.py's), divided by --scale. A seed gives every method the same
initial weights and shift schedule, so Adam and TRAC are compared paired by seed (aggregate.compare).
Within an env, an lr is judged on the seeds that every lr of the sweep has there.

1. Cost: the sweep's runs and run-hours (summary.json's wall_time_s) per env, against one TRAC run's.
2. Leave one env out: the lr picked on the other envs by the best mean rank (each env ranks the lrs by
   their mean cumulative reward, 1 the best; ties to the smaller lr), scored on the target env.
3. Seed splits: every split of the sweep's seeds into PICK_SEEDS picking seeds and the rest as scoring
   seeds: the lr with the best mean on the picking seeds (ties to the smaller lr), scored on the others.
4. An lr drawn uniformly from the grid: the mean over lrs, and per seed the mean over lrs of Adam minus TRAC.
"""

import argparse
import itertools
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from aggregate import (  # noqa: E402
    best_value,
    cell,
    common_seeds,
    compare,
    cumulative_reward,
    load_runs,
    markdown_table,
    note,
    ordered_envs,
    p_text,
    protocol_clash,
)
from sweep import arg_defaults, fail  # noqa: E402

ADAM, FAMILY, TRAC = "adam", "adam_lr", "trac"
PICK_SEEDS = 2


def sweep_of(runs: list) -> dict:
    """{env: {"adam": {lr: {seed: run}}, "trac": {seed: run}}} from the runs of Adam's lr sweep and TRAC."""
    data = {}
    for run in runs:
        if run.method == ADAM or run.method.startswith(FAMILY + "-"):
            lr = float(run.summary["args"].get("learning_rate", arg_defaults(run.summary["script"])["learning_rate"]))
            data.setdefault(run.env, {"adam": {}, "trac": {}})["adam"].setdefault(lr, {})[run.seed] = run
        elif run.method == TRAC:
            data.setdefault(run.env, {"adam": {}, "trac": {}})["trac"][run.seed] = run
    data = {env: d for env, d in data.items() if d["adam"] and d["trac"]}
    for env, d in data.items():  # every lr is scored against TRAC and the other lrs: one protocol for them all
        differ = protocol_clash([run for by_seed in d["adam"].values() for run in by_seed.values()], d["trac"].values())
        if differ:
            fail(f"{env}: the runs of Adam's lr sweep and TRAC differ in {differ}: they cannot be compared")
    return data


def scores(by_seed: dict, scale: float) -> dict:
    return {seed: cumulative_reward(run.rows) / scale for seed, run in by_seed.items()}


def ranks(by_lr: dict, seeds) -> dict:
    """{lr: rank of its mean on `seeds`}, 1 the highest; equal means share the better rank."""
    means = {lr: np.mean([by_lr[lr][s] for s in seeds]) for lr in by_lr}
    return {lr: 1 + sum(other > mean for other in means.values()) for lr, mean in means.items()}


def lr_text(lr: float) -> str:
    return f"{lr:g}"


def diff_text(c, decimals: int) -> str:
    if c.test is None:
        return "–"
    return f"{c.difference:+.{decimals}f} [{c.low:+.{decimals}f}, {c.high:+.{decimals}f}]"


def cost_table(data: dict, envs: list) -> str:
    rows, total_runs, total_h, total_one, missing = [], 0, 0.0, 0.0, 0
    for env in envs:
        adam_runs = [run for by_seed in data[env]["adam"].values() for run in by_seed.values()]
        adam_s = [run.summary.get("wall_time_s") for run in adam_runs]
        trac_s = [run.summary.get("wall_time_s") for run in data[env]["trac"].values()]
        missing += sum(s is None for s in adam_s + trac_s)
        adam_h = sum(s for s in adam_s if s is not None) / 3600
        trac_h = [s / 3600 for s in trac_s if s is not None]
        one = float(np.mean(trac_h)) if trac_h else math.nan
        seeds = len(common_seeds(data[env]["adam"]))
        total_runs, total_h, total_one = total_runs + len(adam_runs), total_h + adam_h, total_one + one
        rows.append(
            [
                env,
                str(len(data[env]["adam"])),
                str(seeds),
                str(len(adam_runs)),
                f"{adam_h:.2f}",
                f"{one:.3f} ({len(trac_h)})",
                f"{adam_h / one:.0f}",
                f"{adam_h / one / seeds:.1f}",
            ]
        )
    rows.append(
        [
            "all envs",
            "",
            "",
            str(total_runs),
            f"{total_h:.2f}",
            f"{total_one:.3f} (one an env)",
            f"{total_h / total_one:.0f}",
            "",
        ]
    )
    text = (
        "Run-hours: the sum of summary.json's wall_time_s / 3600. One TRAC run: the mean over TRAC's runs of the env "
        "(number of runs); for all envs, the sum of the three. Per seed: the sweep's hours over its seeds (the seeds every "
        "lr has), against one TRAC run. The wall times come from shared 2-core machines running one or two runs at a "
        "time (and other work), so they are rough."
    )
    if missing:
        text += f" {missing} run(s) have no wall_time_s and count 0 hours."
    return "\n".join(
        [
            "### Cost: Adam's lr sweep against one TRAC run",
            "",
            markdown_table(
                [
                    "env",
                    "lrs",
                    "seeds",
                    "Adam runs",
                    "Adam run-hours",
                    "one TRAC run, hours (runs)",
                    "sweep / one TRAC run",
                    "per seed: sweep / one TRAC run",
                ],
                rows,
            ),
            "",
            text,
        ]
    )


def leave_one_env_out_table(data: dict, envs: list, scale: float, decimals: int) -> str:
    adam = {env: {lr: scores(by_seed, scale) for lr, by_seed in data[env]["adam"].items()} for env in envs}
    trac = {env: scores(data[env]["trac"], scale) for env in envs}
    rank = {env: ranks(adam[env], common_seeds(adam[env])) for env in envs}
    rows = []
    for target in envs:
        others = [env for env in envs if env != target]
        lrs = sorted(set.intersection(*(set(rank[env]) for env in others)) & set(adam[target])) if others else []
        if not lrs:
            rows.append([target, "–", "–", "–", "–", "–", "–"])
            continue
        mean_rank = {lr: float(np.mean([rank[env][lr] for env in others])) for lr in lrs}
        lr = min(lrs, key=lambda v: (mean_rank[v], v))
        seeds = common_seeds(adam[target])
        own = best_value(adam[target], seeds)
        picked = {s: adam[target][lr][s] for s in seeds}  # a pick rerun at more seeds is scored where the others are
        c = compare(picked, trac[target])
        paired = [trac[target][s] for s in seeds if s in trac[target]]
        rows.append(
            [
                target,
                f"{lr_text(lr)} ({', '.join(str(rank[env][lr]) for env in others)}; {mean_rank[lr]:g})",
                f"{lr_text(own)} (rank {rank[target][lr]} of {len(rank[target])})",
                cell(list(picked.values()), decimals),
                cell(paired, decimals),
                diff_text(c, decimals),
                p_text(c.p),
            ]
        )
    return "\n".join(
        [
            "### Leave one env out: Adam's lr picked on the other envs, scored on the target",
            "",
            markdown_table(
                [
                    "target env",
                    "lr picked (its ranks on the other envs; mean rank)",
                    "target's own best lr (the pick's rank there)",
                    "Adam at the pick",
                    "TRAC, same seeds",
                    "Adam minus TRAC [95%]",
                    "p",
                ],
                rows,
            ),
            "",
            "Rule: in each other env the lrs are ranked by their mean cumulative reward on the seeds every lr has (1 "
            "the best); the pick is the lr with the lowest mean rank over the other envs, ties to the smaller lr. It is "
            "scored on the target's seeds that every lr has. Cells: mean ± standard error (seeds); difference and p: "
            "paired t-test on those seeds.",
        ]
    )


def seed_split_table(data: dict, envs: list, scale: float, decimals: int) -> str:
    rows, splits_seen = [], set()
    for env in envs:
        adam = {lr: scores(by_seed, scale) for lr, by_seed in data[env]["adam"].items()}
        trac = scores(data[env]["trac"], scale)
        seeds = [s for s in common_seeds(adam) if s in trac]
        if len(seeds) <= PICK_SEEDS:
            rows.append([env, "–", "–", "–", "–", "–", "–"])
            continue
        picks, picked, differences = {}, [], []
        for pick in itertools.combinations(seeds, PICK_SEEDS):
            score_seeds = [s for s in seeds if s not in pick]
            lr = best_value(adam, pick)
            picks[lr] = picks.get(lr, 0) + 1
            picked.append(np.mean([adam[lr][s] for s in score_seeds]))
            differences.append(np.mean([adam[lr][s] - trac[s] for s in score_seeds]))
        splits_seen.add((len(seeds), len(differences)))
        own = best_value(adam, seeds)
        in_sample = np.mean([adam[own][s] - trac[s] for s in seeds])
        rows.append(
            [
                env,
                str(len(differences)),
                ", ".join(f"{lr_text(lr)}: {n}" for lr, n in sorted(picks.items(), reverse=True)),
                f"{np.mean(picked):.{decimals}f} [{min(picked):.{decimals}f}, {max(picked):.{decimals}f}]",
                f"{np.mean(differences):+.{decimals}f} [{min(differences):+.{decimals}f}, {max(differences):+.{decimals}f}]",
                f"{sum(d > 0 for d in differences)} of {len(differences)}",
                f"{lr_text(own)}: {in_sample:+.{decimals}f}",
            ]
        )
    sizes = "; ".join(f"{n} seeds, {k} splits" for n, k in sorted(splits_seen))
    return "\n".join(
        [
            f"### Seed splits: Adam's lr picked on {PICK_SEEDS} seeds, scored on the others",
            "",
            markdown_table(
                [
                    "env",
                    "splits",
                    "lr picked: how often",
                    "picked lr's score on the scoring seeds, mean [min, max]",
                    "minus TRAC on those seeds, mean [min, max]",
                    "splits with Adam ahead",
                    "in-sample: best lr on all seeds, minus TRAC",
                ],
                rows,
            ),
            "",
            f"Every split of the seeds that every lr and TRAC have ({sizes}) into {PICK_SEEDS} picking seeds and the rest "
            "as scoring seeds. The pick: the lr with the highest mean cumulative reward on the picking seeds (ties to the "
            "smaller lr). Score: its mean on the scoring seeds; minus TRAC: the mean over the scoring seeds of Adam minus "
            "TRAC at each seed. Mean, min and max over the splits; the splits share seeds, so they are not independent "
            "and no p is given. Last column: the lr picked on all the seeds and scored on the same seeds, for contrast.",
        ]
    )


def random_lr_table(data: dict, envs: list, scale: float, decimals: int) -> str:
    rows = []
    for env in envs:
        adam = {lr: scores(by_seed, scale) for lr, by_seed in data[env]["adam"].items()}
        trac = scores(data[env]["trac"], scale)
        seeds = common_seeds(adam)
        averaged = {s: float(np.mean([adam[lr][s] for lr in adam])) for s in seeds}
        c = compare(averaged, trac)
        paired = [trac[s] for s in seeds if s in trac]
        rows.append(
            [
                env,
                str(len(adam)),
                cell(list(averaged.values()), decimals),
                cell(paired, decimals),
                diff_text(c, decimals),
                p_text(c.p),
            ]
        )
    return "\n".join(
        [
            "### An lr drawn uniformly from the grid",
            "",
            markdown_table(["env", "lrs", "Adam, mean over lrs", "TRAC, same seeds", "Adam minus TRAC [95%]", "p"], rows),
            "",
            "Per seed, the mean over the grid's lrs of Adam's cumulative reward (the seeds every lr has): its mean ± standard "
            "error over seeds is the expected score of an lr drawn uniformly from the grid. Minus TRAC: paired t-test over "
            "the seeds of that per-seed mean minus TRAC's run at the seed.",
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", help="folders searched recursively for run dirs")
    parser.add_argument("--scale", type=float, default=1000.0, help="divide cumulative rewards by this")
    parser.add_argument("--decimals", type=int, default=0)
    args = parser.parse_args()
    if not args.scale > 0:
        fail(f"--scale must be positive, got {args.scale}")
    if args.decimals < 0:
        fail(f"--decimals must be at least 0, got {args.decimals}")
    data = sweep_of(load_runs(args.roots))
    if not data:
        fail("no env under " + ", ".join(args.roots) + " has both Adam's lr sweep and TRAC")
    envs = ordered_envs([run for d in data.values() for run in d["trac"].values()])
    for env in envs:
        note(
            f"{env}: Adam at lr {', '.join(lr_text(lr) for lr in sorted(data[env]['adam'], reverse=True))}; "
            f"seeds every lr has: {', '.join(map(str, common_seeds(data[env]['adam'])))}; "
            f"TRAC seeds {', '.join(map(str, sorted(data[env]['trac'])))}"
        )
    unit = f"cumulative reward / {args.scale:g}"
    print(
        "\n\n".join(
            [
                cost_table(data, envs),
                leave_one_env_out_table(data, envs, args.scale, args.decimals) + f" Numbers: {unit}.",
                seed_split_table(data, envs, args.scale, args.decimals) + f" Numbers: {unit}.",
                random_lr_table(data, envs, args.scale, args.decimals) + f" Numbers: {unit}.",
            ]
        )
    )


if __name__ == "__main__":
    main()
