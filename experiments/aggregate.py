"""Print the paper's Table 1 (cumulative reward per env and method) as markdown, from run dirs.

    python experiments/aggregate.py runs/sweep --scale 1e5 [--per-task] [--include-incomplete] \
        [--methods adam,trac,crelu] [--difference]
    python experiments/aggregate.py runs/sweep --best-setting adamw    # "<env> <weight decay>" lines
    python experiments/aggregate.py runs/sweep --metric dormant_fraction --metric grad_norm    # any per-update field

Every folder under the roots that holds summary.json and metrics.jsonl (or metrics.jsonl.gz, as
results/ keeps them) is a run. Its env and method come from the args it saved (sweep.py's
method_of), so any run dir layout works. Cumulative reward is
recomputed from metrics.jsonl: the sum over updates of episode_return, an update with no finished
episode counting the most recent value (0 before the first). Notes and warnings go to stderr.

A run dir that cannot be trusted is left out with a one-line warning naming it, and the tables are
made from the others (a note at the end counts what was left out): a summary.json that is not JSON
or lacks a field the tables need; a metrics file that cannot be read (a truncated or damaged gzip,
a line that is not a JSON object); and a summary.json and metrics file that disagree: the updates
in metrics.jsonl must be 1, 2, 3, ... in order, as many as summary.json's `updates` for a completed
run (at least as many for an incomplete one, whose metrics run ahead of its last checkpoint). Two
processes writing one run dir leave such a disagreement. Leaving the run out, rather than refusing
the whole tree, keeps one damaged run from hiding the rest; the warning says which one to look at.
"""

import argparse
import gzip
import json
import math
import os
import shlex
import sys
import zlib
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from sweep import (
    METHODS,
    SummaryError,
    arg_defaults,
    env_label,
    fail,
    method_of,
    normalized,
    parameter_type,
    parse_flags,
    parse_method_specs,
    parse_seeds,
    read_summary,
    suite_of,
    swept_parameter,
)

SUITE_ORDER = ("control", "procgen", "atari", "minatar")


def note(message: str) -> None:
    print(message, file=sys.stderr)


@dataclass
class Run:
    path: str
    summary: dict
    rows: list
    suite: str
    env: str
    method: str
    seed: int
    protocol: dict = field(default_factory=dict)  # the run's protocol flags (see protocol_of)

    @property
    def completed(self) -> bool:
        return bool(self.summary.get("completed"))


class RunFileError(Exception):
    """A run file that cannot be read, or that contradicts the other; the message names it."""


# What the tables read from a summary.json besides its args.
SUMMARY_FIELDS = ("script", "seed", "completed", "updates", "cumulative_reward")


def table_summary(run_dir: str) -> dict:
    """sweep.read_summary, with the fields the tables need: RunFileError names the file and what is wrong."""
    try:
        summary = read_summary(run_dir)
    except SummaryError as error:
        raise RunFileError(str(error)) from None
    missing = [field for field in SUMMARY_FIELDS if field not in summary]
    if missing:
        raise RunFileError(f"{os.path.join(run_dir, 'summary.json')} lacks {', '.join(missing)}")
    return summary


def read_metrics(path: str) -> list:
    rows = []
    try:
        with gzip.open(path, "rt") if path.endswith(".gz") else open(path) as f:
            for line in f:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:  # a hard kill can leave half a line; the rest is sound
                    break
                if not isinstance(row, dict):
                    raise RunFileError(f"{path}: line {len(rows) + 1} is not a JSON object")
                rows.append(row)
    except (OSError, EOFError, zlib.error, UnicodeDecodeError) as error:
        # EOFError: a gzip cut short; OSError: not a gzip at all (BadGzipFile) or not readable.
        raise RunFileError(f"{path} is truncated or damaged ({error})") from None
    return rows


def disagreement(summary: dict, rows: list, metrics_name: str):
    """Why summary.json and the metrics cannot both be right, or None: the metrics' updates must be
    1, 2, 3, ... and, for a completed run, exactly summary.json's `updates` of them."""
    updates = [row.get("update") for row in rows]
    if updates != list(range(1, len(rows) + 1)):
        position = next(i for i, update in enumerate(updates) if update != i + 1)
        return f"{metrics_name}'s line {position + 1} is update {updates[position]}, not {position + 1}"
    expected = summary["updates"]
    if summary.get("completed") and len(rows) != expected:
        return f"summary.json says completed at {expected} updates, {metrics_name} has {len(rows)}"
    if not summary.get("completed") and len(rows) < expected:
        return f"summary.json says {expected} updates, {metrics_name} has only {len(rows)}"
    return None


def carried_returns(rows: list) -> np.ndarray:
    """episode_return per update, an update with none carrying the last value (0 before the first)."""
    carried, last = [], 0.0
    for row in rows:
        if row.get("episode_return") is not None:
            last = float(row["episode_return"])
        carried.append(last)
    return np.array(carried, dtype=float)


def cumulative_reward(rows: list) -> float:
    return float(carried_returns(rows).sum())


def task_mean_returns(rows: list, num_tasks: int) -> list:
    """Per task, the mean of its updates' non-null episode_return (None if it has none)."""
    returns = [[] for _ in range(num_tasks)]
    for row in rows:
        if row.get("episode_return") is not None and row["task"] < num_tasks:
            returns[row["task"]].append(row["episode_return"])
    return [float(np.mean(r)) if r else None for r in returns]


# Args that say where a run lives or who watches it, and the seed and env: runs that differ in them share a protocol.
NOT_PROTOCOL = (
    "seed",
    "env_id",
    "games",
    "cuda",
    "track",
    "wandb_project_name",
    "wandb_entity",
    "checkpoint_every",
    "run_dir",
    "resume",
    "exp_name",
)


def protocol_of(summary: dict, method: str, custom: dict) -> dict:
    """The run's protocol flags: its saved args but the method's own (the method args, which its name pins, and a
    custom method's flags) and NOT_PROTOCOL. Two runs are pooled or compared only where these agree."""
    args = summary.get("args")
    if not isinstance(args, dict):
        return {}
    own = {"optimizer", *arg_defaults(summary["script"])}
    for name, flags in (custom or {}).items():
        if method == name or method.startswith(name + "-"):
            own |= set(parse_flags(shlex.split(flags)))
    return {arg: value for arg, value in args.items() if arg not in own and arg not in NOT_PROTOCOL}


def protocol_differences(protocols: list) -> list:
    """The flags whose values differ between these protocols (flags that only some of them have are left alone: a
    script that lacks a flag runs at its default)."""
    if not protocols:
        return []
    shared = set.intersection(*(set(protocol) for protocol in protocols))
    return sorted(arg for arg in shared if len({normalized(protocol[arg]) for protocol in protocols}) > 1)


def flag_text(arg: str) -> str:
    return "--" + arg.replace("_", "-")


def value_text(value) -> str:
    return ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def protocol_clash(*cells) -> str:
    """None if the runs of these cells (lists of runs) share every protocol flag; else a text naming the first flag
    that differs and its values: "--updates-per-task 40 vs 6"."""
    protocols = [run.protocol for runs in cells for run in runs]
    differing = protocol_differences(protocols)
    if not differing:
        return None
    arg = differing[0]
    values = list(dict.fromkeys(value_text(p[arg]) for p in protocols))
    more = f" (and {', '.join(map(flag_text, differing[1:]))})" if len(differing) > 1 else ""
    return f"{flag_text(arg)} {' vs '.join(values)}{more}"


def split_mixed_cells(runs: list) -> None:
    """Runs of one env and method whose protocol flags differ are not pooled: each protocol becomes a cell of its
    own, `<method> [<flag>=<value>, ...]` after the flags that differ, and a note says so."""
    cells = {}
    for run in runs:
        cells.setdefault((run.env, run.method), []).append(run)
    for (env, method), members in cells.items():
        differing = protocol_differences([run.protocol for run in members])
        if not differing:
            continue
        for run in members:
            run.method = f"{method} [{', '.join(f'{arg}={value_text(run.protocol[arg])}' for arg in differing)}]"
        names = sorted({run.method for run in members})
        note(
            f"note: the {env}/{method} runs differ in {', '.join(map(flag_text, differing))}: not pooled, but "
            f"cells of their own: {'; '.join(names)}"
        )


def base_method(name: str) -> str:
    """The method a cell's name stands for: split_mixed_cells' `trac [shift=gravity]` is trac's."""
    return name.split(" [")[0]


def load_runs(roots: list, include_incomplete: bool = False, custom: dict = None) -> list:
    """The runs under the roots, one per (env, method, seed); incomplete ones only if asked. Run dirs
    that cannot be trusted are left out with a warning (see the module's docstring); runs whose protocol
    flags differ are kept in cells of their own (split_mixed_cells)."""
    runs, incomplete, left_out = [], 0, 0
    for root in roots:
        if not os.path.isdir(root):
            fail(f"{root} is not a folder")
        for path, dirs, files in sorted(os.walk(root)):
            dirs.sort()
            if "summary.json" not in files:
                continue
            metrics_name = next((n for n in ("metrics.jsonl", "metrics.jsonl.gz") if n in files), None)
            if metrics_name is None:
                note(f"warning: {path} has summary.json but no metrics.jsonl; left out")
                left_out += 1
                continue
            try:
                summary = table_summary(path)
                if not summary["completed"] and not include_incomplete:
                    incomplete += 1
                    continue
                rows = read_metrics(os.path.join(path, metrics_name))
                problem = disagreement(summary, rows, metrics_name)
                if problem:
                    raise RunFileError(f"{path}: {problem} (two processes writing one run dir leave this)")
                saved = summary.get("args", summary)
                method = method_of(saved, summary["script"], custom)
                run = Run(
                    path,
                    summary,
                    rows,
                    suite_of(summary["script"]),
                    env_label(saved),
                    method,
                    summary["seed"],
                    protocol_of(summary, method, custom),
                )
            except (RunFileError, KeyError) as error:  # KeyError: the args lack env_id (or games)
                reason = f"{path}/summary.json lacks {error}" if isinstance(error, KeyError) else str(error)
                note(f"warning: {reason}; left out")
                left_out += 1
                continue
            if not run.completed:
                incomplete += 1
            elif not math.isclose(cumulative_reward(run.rows), summary["cumulative_reward"], rel_tol=1e-6, abs_tol=1e-6):
                note(
                    f"warning: {path}: summary.json's cumulative_reward {summary['cumulative_reward']} is not "
                    f"metrics.jsonl's {cumulative_reward(run.rows)}; using metrics.jsonl"
                )
            runs.append(run)
    if incomplete:
        note(
            f"note: {incomplete} incomplete run(s) found; "
            + ("included (partial sums)" if include_incomplete else "skipped (--include-incomplete counts them)")
        )
    if left_out:
        note(f"note: {left_out} run dir(s) left out, named in the warnings above")
    split_mixed_cells(runs)
    seen, unique = {}, []
    for run in runs:
        key = (run.env, run.method, run.seed)
        if key in seen:
            note(f"warning: {run.path} repeats {run.env}/{run.method}/seed{run.seed} of {seen[key]}; left out")
            continue
        seen[key] = run.path
        unique.append(run)
    return unique


def group_runs(runs: list) -> dict:
    """{(env, method): [runs]}; warns about groups whose runs differ in length."""
    groups = {}
    for run in runs:
        groups.setdefault((run.env, run.method), []).append(run)
    for (env, method), members in groups.items():
        if len({len(run.rows) for run in members}) > 1:
            note(
                f"warning: the {env}/{method} runs differ in length ({sorted({len(r.rows) for r in members})} "
                f"updates); their sums are not comparable"
            )
    return groups


def ordered_envs(runs: list) -> list:
    suites = {run.env: run.suite for run in runs}
    rank = {suite: i for i, suite in enumerate(SUITE_ORDER)}
    return sorted(suites, key=lambda env: (rank.get(suites[env], len(rank)), suites[env], env))


def ordered_methods(runs: list) -> list:
    names = {run.method for run in runs}
    table = list(METHODS)
    return sorted(names, key=lambda m: (table.index(base_method(m)) if base_method(m) in table else len(table), m))


def keep_methods(runs: list, spec: str) -> tuple:
    """--methods a,b,c: the runs of those methods only, and the methods in that order (the tables'
    columns, the plots' legend; a method split by split_mixed_cells gives all its cells). Fails in
    one line naming a method that has no runs."""
    order = list(dict.fromkeys(m.strip() for m in spec.split(",") if m.strip()))
    found = ordered_methods(runs)
    cells = {m: [name for name in found if m in (name, base_method(name))] for m in order}
    missing = [m for m in order if not cells[m]]
    if not order or missing:
        fail(f"--methods {spec!r}: no runs of {', '.join(missing) or 'any method'}; the runs hold {', '.join(found)}")
    order = list(dict.fromkeys(name for m in order for name in cells[m]))
    return [run for run in runs if run.method in order], order


def mean_se(values) -> tuple:
    values = np.asarray(values, dtype=float)
    se = values.std(ddof=1) / math.sqrt(len(values)) if len(values) > 1 else math.nan
    return float(values.mean()), float(se)


# Seed k gives every method of a script the same shift schedule, the same episode seeds and, where the
# networks have the same shape, the same initial weights (tests/test_paired_seeds.py checks it), so two
# methods' runs at one seed are a pair. The rule of every p-value and interval here: pair on the seeds both methods
# have when there are at least MIN_COMMON_SEEDS of them (the other seeds are dropped, and the tables say how many);
# otherwise Welch's unpaired test on all the seeds of each; – where that too has fewer than 2 a side.
MIN_COMMON_SEEDS = 2
PAIRING_RULE = (
    f"paired t-test (scipy.stats.ttest_rel) on the seeds both methods have (a seed gives every "
    f"method the same shift schedule and episode seeds, and the same initial weights where the networks "
    f"match), when they have at least {MIN_COMMON_SEEDS} "
    f"in common (a method's other seeds are left out); otherwise Welch's t-test on all their seeds "
    f"(unequal variances, scipy.stats.ttest_ind(equal_var=False)); – where either side has fewer than 2"
)


@dataclass
class Comparison:
    """`mine` minus `theirs` under the pairing rule: test is "paired", "Welch" or None (too few seeds);
    difference is the paired mean difference over the common seeds, or Welch's difference of the means."""

    test: object
    difference: float
    low: float
    high: float
    p: float
    n_mine: int
    n_theirs: int
    n_common: int

    def seeds_text(self) -> str:
        if self.test == "paired":
            if self.n_common == self.n_mine == self.n_theirs:
                return f"paired, {self.n_common} seeds"
            return f"paired, {self.n_common} seeds of {self.n_mine} vs {self.n_theirs}"
        return f"Welch, {self.n_mine} vs {self.n_theirs}"


def compare(mine: dict, theirs: dict) -> Comparison:
    """mine, theirs: {seed: value} of two methods in one env (see MIN_COMMON_SEEDS for the rule)."""
    common = sorted(set(mine) & set(theirs))
    sizes = (len(mine), len(theirs), len(common))
    if len(common) >= MIN_COMMON_SEEDS:
        a, b = [mine[seed] for seed in common], [theirs[seed] for seed in common]
        result, test, difference = stats.ttest_rel(a, b), "paired", float(np.mean(np.subtract(a, b)))
    elif len(mine) >= 2 and len(theirs) >= 2:
        a, b = list(mine.values()), list(theirs.values())
        result, test, difference = stats.ttest_ind(a, b, equal_var=False), "Welch", float(np.mean(a) - np.mean(b))
    else:
        return Comparison(None, math.nan, math.nan, math.nan, math.nan, *sizes)
    low, high = result.confidence_interval(0.95)
    return Comparison(test, difference, float(low), float(high), float(result.pvalue), *sizes)


# The cell of a pair of methods whose runs differ in a protocol flag: no number, and clashes_note says why.
NOT_COMPARED = Comparison(None, math.nan, math.nan, math.nan, math.nan, 0, 0, 0)


def clash(groups: dict, env: str, a: str, b: str, clashes: dict) -> str:
    """protocol_clash of the runs of methods a and b in env, also kept in clashes[(env, a, b)]; None if they agree."""
    found = protocol_clash(groups.get((env, a), []), groups.get((env, b), []))
    if found:
        clashes[(env, a, b)] = found
    return found


def clashes_note(clashes: dict) -> str:
    """The line that says which pairs were not compared, and the flag they differ in ("" if none)."""
    if not clashes:
        return ""
    pairs = "; ".join(f"{env} {a} vs {b}: {why}" for (env, a, b), why in clashes.items())
    return f" Not compared, since their runs differ in a protocol flag (–): {pairs}."


def comparison_note(comparisons: list) -> str:
    """Which of a table's comparisons were paired, on all seeds or fewer, and which were Welch's."""
    made = [c for c in comparisons if c.test]
    paired = [c for c in made if c.test == "paired"]
    dropped = [c for c in paired if not c.n_common == c.n_mine == c.n_theirs]
    welch = len(made) - len(paired)
    text = f"Here {len(paired)} of the {len(made)} comparisons are paired"
    if dropped:
        fewer = "; ".join(sorted({c.seeds_text() for c in dropped}))
        text += f" ({len(dropped)} of them on fewer seeds than a method has: {fewer})"
    return text + (f" and {welch} Welch's." if welch else ".")


def markdown_table(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def cell(values, decimals: int) -> str:
    if len(values) == 0:
        return "–"
    mean, se = mean_se(values)
    return f"{mean:.{decimals}f}" + ("" if math.isnan(se) else f" ± {se:.{decimals}f}") + f" ({len(values)})"


def p_text(p: float) -> str:
    return "–" if math.isnan(p) else f"{p:.3g}"


def cumulative_sums(groups: dict, scale: float) -> dict:
    """{(env, method): each run's cumulative reward / scale}, the numbers of every cumulative-reward table."""
    return {key: [cumulative_reward(run.rows) / scale for run in members] for key, members in groups.items()}


def cumulative_sums_by_seed(groups: dict, scale: float) -> dict:
    """{(env, method): {seed: the run's cumulative reward / scale}}, the numbers the tests pair by seed."""
    return {key: {run.seed: cumulative_reward(run.rows) / scale for run in members} for key, members in groups.items()}


def table1(runs: list, groups: dict, methods: list, scale: float, decimals: int, ours: str, baseline: str) -> str:
    envs = ordered_envs(runs)
    sums = cumulative_sums(groups, scale)
    scale_text = "" if scale == 1 else f" (divided by {scale:g})"
    out = [
        f"### Cumulative reward{scale_text}: mean ± standard error over seeds (number of seeds)",
        "",
        markdown_table(["env", *methods], [[env, *(cell(sums.get((env, m), []), decimals) for m in methods)] for env in envs]),
    ]

    others = [m for m in methods if m != ours]
    if ours not in methods or not others:
        return "\n".join(out)
    suites = {run.env: run.suite for run in runs}
    by_seed = cumulative_sums_by_seed(groups, scale)
    improvement, rows, comparisons, clashes = {}, [], [], {}
    for env in envs:
        mine, base = sums.get((env, ours), []), sums.get((env, baseline), [])
        if mine and base and np.mean(base) != 0 and not clash(groups, env, ours, baseline, clashes):
            improvement[env] = (np.mean(mine) - np.mean(base)) / abs(np.mean(base))
        row = [
            NOT_COMPARED
            if clash(groups, env, ours, m, clashes)
            else compare(by_seed.get((env, ours), {}), by_seed.get((env, m), {}))
            for m in others
        ]
        comparisons += row
        rows.append([env, f"{improvement[env]:+.1%}" if env in improvement else "–", *(p_text(c.p) for c in row)])
    for suite in dict.fromkeys(suites[env] for env in envs):
        in_suite = [improvement[env] for env in envs if suites[env] == suite and env in improvement]
        if in_suite:
            rows.append(
                [
                    f"**{suite}** (mean over {len(in_suite)} env{'s' * (len(in_suite) > 1)})",
                    f"{np.mean(in_suite):+.1%}",
                    *[""] * len(others),
                ]
            )
    out += [
        "",
        f"### {ours} against the others",
        "",
        markdown_table(["env", f"normalized improvement over {baseline}", *(f"p vs {m}" for m in others)], rows),
        "",
        f"Normalized improvement: ({ours} - {baseline}) / |{baseline}|, on the mean cumulative rewards over seeds "
        f"of each env; a suite's number is the mean over its envs (the paper reports normalized improvement per "
        f"suite). p: two-sided, between the per-seed cumulative rewards of {ours} and the other method: a "
        f"{PAIRING_RULE}. {comparison_note(comparisons)}" + clashes_note(clashes),
    ]
    return "\n".join(out)


def holm(p_values: list) -> list:
    """Holm's step-down adjustment: the k-th smallest p times (m - k + 1), made monotone, capped at 1."""
    order, adjusted, running = np.argsort(p_values), [0.0] * len(p_values), 0.0
    for rank, index in enumerate(order):
        running = max(running, min(1.0, (len(p_values) - rank) * p_values[index]))
        adjusted[index] = running
    return adjusted


def difference_table(
    runs: list,
    groups: dict,
    methods: list,
    scale: float,
    decimals: int,
    ours: str,
    with_holm: bool = False,
    by_seed: dict = None,
    what: str = None,
) -> str:
    """`ours` minus each other method, with its 95% confidence interval, under the pairing rule (see
    MIN_COMMON_SEEDS): the mean of the per-seed differences over the seeds both have and the paired t
    interval, or, with fewer than 2 common seeds, the difference of the means and Welch's interval
    (Welch-Satterthwaite degrees of freedom). Each cell says which, and on how many seeds. with_holm: then each
    comparison's p, raw and Holm-adjusted over the table's comparisons as one family. The numbers compared are
    the runs' cumulative rewards / scale, or by_seed's {(env, method): {seed: value}}, which `what` then names."""
    others, rows, comparisons, clashes, tested = [m for m in methods if m != ours], [], [], {}, []
    if by_seed is None:
        by_seed = cumulative_sums_by_seed(groups, scale)
        what = "difference of cumulative rewards" + ("" if scale == 1 else f", divided by {scale:g}")
    for env in ordered_envs(runs):
        row, cells = [env], []
        for other in others:
            c = (
                NOT_COMPARED
                if clash(groups, env, ours, other, clashes)
                else compare(by_seed.get((env, ours), {}), by_seed.get((env, other), {}))
            )
            if not c.test:
                row.append("–")
                cells.append(None)
                continue
            comparisons.append(c)
            cells.append(c)
            row.append(f"{c.difference:+.{decimals}f} [{c.low:+.{decimals}f}, {c.high:+.{decimals}f}] ({c.seeds_text()})")
        rows.append(row)
        tested.append((env, cells))
    holm_lines = []
    if with_holm and comparisons:
        adjusted = dict(zip(map(id, comparisons), holm([c.p for c in comparisons])))
        p_rows = [
            [env, *("–" if c is None else f"{p_text(c.p)} ({p_text(adjusted[id(c)])})" for c in cells)]
            for env, cells in tested
        ]
        holm_lines = [
            "",
            f"### {ours} against the others: p, raw (Holm-adjusted over this table's {len(comparisons)} comparisons)",
            "",
            markdown_table(["env", *(f"{ours} vs {m}" for m in others)], p_rows),
        ]
    return "\n".join(
        [
            f"### {ours} minus the others: {what} [95% confidence interval] (test, seeds)",
            "",
            markdown_table(["env", *(f"{ours} - {m}" for m in others)], rows),
            "",
            "Paired where both methods have at least 2 seeds in common: the mean over those seeds of the "
            "per-seed difference, and the paired t interval, scipy.stats.ttest_rel(...).confidence_interval"
            '(0.95) ("paired, n seeds of a vs b" where a method\'s other seeds are left out). Otherwise the '
            "difference of the means over all seeds and Welch's interval, scipy.stats.ttest_ind(equal_var="
            'False).confidence_interval(0.95) ("Welch, a vs b"); – where either method has fewer than 2 '
            f"seeds. The p-values follow the same rule. {comparison_note(comparisons)}" + clashes_note(clashes),
            *holm_lines,
        ]
    )


def per_task_tables(runs: list, groups: dict, all_methods: list, decimals: int) -> str:
    out = []
    for env in ordered_envs(runs):
        methods = [m for m in all_methods if (env, m) in groups]
        num_tasks = max(
            max(run.summary.get("num_tasks") or 0, 1 + max((row["task"] for row in run.rows), default=0))
            for m in methods
            for run in groups[(env, m)]
        )
        rows = []
        for method in methods:
            means = [task_mean_returns(run.rows, num_tasks) for run in groups[(env, method)]]
            rows.append(
                [method, *(cell([m[task] for m in means if m[task] is not None], decimals) for task in range(num_tasks))]
            )
        out += [
            f"### Mean return per task: {env} mean ± standard error over seeds (number of seeds)",
            "",
            markdown_table(["method", *(f"task {t + 1}" for t in range(num_tasks))], rows),
            "",
        ]
    return "\n".join(out)


def optimizer_steps(row: dict, args: dict) -> int:
    """The optimizer steps of one update: epochs x minibatches (control: of --minibatch-size rows of its batch)."""
    if "num_minibatches" in args:
        return args["update_epochs"] * args["num_minibatches"]
    return args["update_epochs"] * math.ceil(row["batch_size"] / args["minibatch_size"])


def scale_stats(run: Run) -> dict:
    """How a run's S sat at 0 (None for a run without S): the share of updates that ended with S <= 0, the update from
    which every update ended so (the authors' absorbing reset; None if S rose again), the median S of the updates'
    ends (near 0: the weights near their initial point, theta_ref + S * displacement), and, where the run logs
    scale_clips, the share of optimizer steps it counts (ours: a step whose new S was clipped to 0; trac-official: a
    step after which S <= 0)."""
    rows = [row for row in run.rows if row.get("scale") is not None]
    if not rows:
        return None
    at_zero = [row["scale"] <= 0 for row in rows]
    positive = [row["update"] for row, zero in zip(rows, at_zero) if not zero]
    stuck_from = (positive[-1] + 1 if positive else rows[0]["update"]) if at_zero[-1] else None
    clipped = None  # a share of steps only where every update counted them
    if all(row.get("scale_clips") is not None for row in rows):
        steps = sum(optimizer_steps(row, run.summary["args"]) for row in rows)
        clipped = sum(row["scale_clips"] for row in rows) / steps
    median = float(np.median([row["scale"] for row in rows]))
    return {"clipped_share": clipped, "zero_share": sum(at_zero) / len(rows), "stuck_from": stuck_from, "median": median}


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def numeric_fields(runs: list) -> list:
    """The fields that some metrics row of these runs holds as a number: what --metric can read."""
    return sorted({name for run in runs for row in run.rows for name, value in row.items() if is_number(value)})


def check_metrics(runs: list, metrics: list) -> None:
    """Refuse, in one line naming the fields there are, a --metric that no metrics row of these runs holds as a number."""
    available = numeric_fields(runs)
    missing = [metric for metric in metrics if metric not in available]
    if missing:
        fail(f"--metric {missing[0]!r}: no metrics row of these runs holds it as a number; they hold {', '.join(available)}")


def metric_values(run: Run, metric: str) -> np.ndarray:
    """A field per update of a run, NaN where a row has no number for it (a null: S with adam, before a warm start)."""
    return np.array([row[metric] if is_number(row.get(metric)) else np.nan for row in run.rows], dtype=float)


def metric_means_by_seed(groups: dict, metric: str, updates: tuple = None) -> dict:
    """{(env, method): {seed: the run's mean of the field `metric` over its updates that hold it}} (those from
    updates[0] to updates[1] only, if given; a run none of whose rows there holds it is left out)."""
    first, last = updates or (1, None)
    by_seed = {}
    for key, members in groups.items():
        curves = {run.seed: metric_values(run, metric)[first - 1 : last] for run in members}
        means = {seed: float(np.mean(c[~np.isnan(c)])) for seed, c in curves.items() if not np.isnan(c).all()}
        if means:
            by_seed[key] = means
    return by_seed


def metric_cell(means: list) -> str:
    """A field's run means as a cell: their mean ± standard error (4 and 2 significant digits) and how many; – if none."""
    if not means:
        return "–"
    mean, se = mean_se(means)
    return f"{mean:.4g}" + ("" if math.isnan(se) else f" ± {se:.2g}") + f" ({len(means)})"


def parse_updates(text: str, flag: str = "--updates") -> tuple:
    """'FIRST-LAST' as (FIRST, LAST), 1 <= FIRST <= LAST; refuses anything else in one line naming the flag."""
    first, _, last = text.partition("-")
    if not (first.isdigit() and last.isdigit() and 1 <= int(first) <= int(last)):
        fail(f"{flag} {text!r}: write two update numbers FIRST-LAST with 1 <= FIRST <= LAST, e.g. 1-200")
    return int(first), int(last)


def metric_table(runs: list, by_seed: dict, methods: list, metric: str, updates: tuple = None) -> str:
    """One row per env: each run's mean of the field `metric` over its updates that hold it (those from updates[0] to
    updates[1] only, if given: metric_means_by_seed's by_seed), then mean ± standard error over those runs (– where no
    run of the method holds it)."""
    rows, (first, last) = [], updates or (1, None)
    for env in ordered_envs(runs):
        row = [env]
        for method in methods:
            row.append(metric_cell(list(by_seed.get((env, method), {}).values())))
        rows.append(row)
    window = "" if updates is None else f" {first}-{last}"
    return "\n".join(
        [
            f"### {metric}: mean over a run's updates{window}, mean ± standard error over seeds (number of seeds)",
            "",
            markdown_table(["env", *methods], rows),
            "",
            f"Each run's {metric} averaged over the updates whose metrics row holds it as a number (nulls left out), "
            "then over the runs of the method that hold it.",
        ]
    )


def scale_clips_table(runs: list, groups: dict, methods: list) -> str:
    """One row per env and method that logs S: how often and how long it sat at 0 (– where no run logs scale_clips)."""
    rows = []
    for env in ordered_envs(runs):
        for method in methods:
            stats = [scale_stats(run) for run in groups.get((env, method), [])]
            stats = [s for s in stats if s is not None]
            if not stats:
                continue
            stuck = sorted(s["stuck_from"] for s in stats if s["stuck_from"] is not None)
            rows.append(
                [
                    env,
                    method,
                    cell([100 * s["clipped_share"] for s in stats if s["clipped_share"] is not None], 2),
                    f"{sum(s['zero_share'] > 0 for s in stats)} of {len(stats)}",
                    cell([100 * s["zero_share"] for s in stats], 2),
                    f"{len(stuck)} of {len(stats)}" + (f" (updates {', '.join(map(str, stuck))})" if stuck else ""),
                    "{:.2g} [{:.2g}, {:.2g}]".format(*np.percentile([s["median"] for s in stats], [50, 0, 100])),
                ]
            )
    header = [
        "env",
        "method",
        "% of steps at S = 0 (scale_clips)",
        "runs with an update ending at S <= 0",
        "% of such updates",
        "stuck at S <= 0",
        "median S of an update's end: median [min, max] over seeds",
    ]
    return "\n".join(
        [
            "### The scale S at 0: % of optimizer steps counted by scale_clips and % of updates ending with S <= 0 "
            "(mean ± standard error over seeds, number of seeds), and the runs whose S stayed <= 0 from an update to "
            "the end (from which update), and the median over a run's updates of S at the update's end",
            "",
            markdown_table(header, rows),
        ]
    )


def return_range(groups: dict, env: str, methods: list) -> tuple:
    """The lowest and highest episode_return of any update of any run of env and those methods."""
    returns = [
        row["episode_return"]
        for m in methods
        for run in groups.get((env, m), [])
        for row in run.rows
        if row.get("episode_return") is not None
    ]
    if not returns or min(returns) == max(returns):  # nothing to map to [0, 1]
        fail(
            f"{env} cannot be normalized: "
            + (f"every episode_return of its runs is {returns[0]:g}" if returns else "its runs have no finished episode")
        )
    return min(returns), max(returns)


def normalized_scores(groups: dict, env: str, methods: list) -> tuple:
    """((lowest, highest) return, {method: per-seed mean normalized reward}) (see normalized_table)."""
    low, high = return_range(groups, env, methods)
    return (low, high), {
        m: [float(np.mean((carried_returns(run.rows) - low) / (high - low))) for run in groups.get((env, m), [])]
        for m in methods
    }


def normalized_table(runs: list, groups: dict, methods: list, ours: str) -> str:
    """The paper's "mean normalized reward" (its TRAC vs Mechanic table), which it does not define.
    Ours: each update's episode_return (carried as in the metric) mapped to [0, 1] by the lowest and
    highest episode_return of any update of any run of that env in the table, then averaged over the
    run's updates; mean ± standard error over seeds, and the p against `ours` (the pairing rule of compare())."""
    out_rows, clashes = [], {}
    for env in ordered_envs(runs):
        (low, high), scores = normalized_scores(groups, env, methods)
        seeds = {m: [run.seed for run in groups.get((env, m), [])] for m in methods}
        paired = {m: dict(zip(seeds[m], scores[m])) for m in methods}
        out_rows.append(
            [
                env,
                f"{low:.1f} to {high:.1f}",
                *(cell(scores[m], 3) for m in methods),
                *(
                    "–" if clash(groups, env, ours, m, clashes) else p_text(compare(paired.get(ours, {}), paired[m]).p)
                    for m in methods
                    if m != ours
                ),
            ]
        )
    header = ["env", "return range", *methods, *(f"p {ours} vs {m}" for m in methods if m != ours)]
    return "\n".join(
        [
            "### Mean normalized reward: mean ± standard error over seeds (number of seeds)",
            "",
            markdown_table(header, out_rows),
            "",
            "Each update's mean episode return (an update without a finished episode carrying the last), "
            "mapped to [0, 1] by the lowest and highest such return of any update of any run of that env "
            "in this table, then averaged over the run's updates. p: two-sided, on those per-seed scores: a "
            f"{PAIRING_RULE}." + clashes_note(clashes),
        ]
    )


def common_seeds(by_value: dict) -> list:
    """The seeds that every value of a swept parameter ({value: {seed: ...}}) has: the ones its values are judged on."""
    return sorted(set.intersection(*(set(by_seed) for by_seed in by_value.values())))


def best_value(by_value: dict, seeds) -> float:
    """The value of {value: {seed: cumulative reward}} with the highest mean on `seeds` (ties: the smallest value)."""
    means = {value: np.mean([by_seed[seed] for seed in seeds]) for value, by_seed in by_value.items()}
    return max(sorted(means), key=means.get)


def best_settings(runs: list, name: str) -> dict:
    """{env: (value, mean cumulative reward, seeds)}: for a method with a swept parameter (adamw's
    weight decay, l2init's lambda, adam_lr's learning rate), the value whose runs have the highest mean cumulative reward in
    each env (ties: the smallest value), on the seeds that every value of that env has. So the
    pick is the sweep's and stays put once the winner has been rerun at more seeds."""
    param = swept_parameter(name)
    if param is None or parameter_type(param) is not float:
        swept = [method for method in METHODS if swept_parameter(method) and parameter_type(swept_parameter(method)) is float]
        fail(f"--best-setting {name!r}: not a method with a swept number ({', '.join(swept)})")
    rewards, considered = {}, {}
    for run in runs:
        if run.method == name or run.method.startswith(name + "-"):
            considered.setdefault(run.env, []).append(run)
            value = float(run.summary["args"].get(param, arg_defaults(run.summary["script"])[param]))
            seed = run.summary["args"].get("seed")
            rewards.setdefault(run.env, {}).setdefault(value, {})[seed] = cumulative_reward(run.rows)
    if not rewards:
        fail(f"--best-setting {name!r}: no runs of {name}")
    best = {}
    for env, by_value in rewards.items():
        differ = protocol_clash(considered[env])
        if differ:
            fail(f"--best-setting {name!r}: the {env} runs of {name} differ in {differ}: no value can be picked over them")
        seeds = common_seeds(by_value)
        if not seeds:
            fail(f"--best-setting {name!r}: no seed that every value of {env} has")
        value = best_value(by_value, seeds)
        best[env] = (value, float(np.mean([by_value[value][seed] for seed in seeds])), seeds)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", help="folders searched recursively for run dirs")
    parser.add_argument("--scale", type=float, default=1.0, help="divide cumulative rewards by this (the paper: 1e5)")
    parser.add_argument("--decimals", type=int, default=2)
    parser.add_argument("--per-task", action="store_true", help="also print each env's mean return per task")
    parser.add_argument("--include-incomplete", action="store_true", help="count runs that did not complete")
    parser.add_argument("--ours", default="trac", help="the method compared against the others")
    parser.add_argument("--baseline", default="adam", help="the method normalized improvement is relative to")
    parser.add_argument(
        "--method",
        action="append",
        default=[],
        metavar="NAME=FLAGS",
        help="a custom method of the sweep, to name its runs (repeatable)",
    )
    parser.add_argument("--methods", help="only these methods, in this order: adam,trac,l2init-5,...")
    parser.add_argument("--seeds", help="only the runs of these seeds, e.g. 6-10 (a held-out check) or 1,3,8")
    parser.add_argument(
        "--normalized", action="store_true", help="also print the mean normalized reward (the paper's TRAC vs Mechanic table)"
    )
    parser.add_argument(
        "--difference",
        action="store_true",
        help="also print --ours minus each other method, with a 95%% confidence interval (of the cumulative "
        "reward, and of each --metric's run means)",
    )
    parser.add_argument(
        "--holm",
        action="store_true",
        help="with --difference: also each p, raw and Holm-adjusted over that table's comparisons",
    )
    parser.add_argument(
        "--scale-clips", action="store_true", help="also print how often and how long TRAC's S sat at 0 (scale_clips)"
    )
    parser.add_argument(
        "--metric",
        action="append",
        default=[],
        metavar="FIELD",
        help="also print this per-update field of metrics.jsonl (dormant_fraction, grad_norm, ...: any numeric one), "
        "its mean over each run's updates (repeatable)",
    )
    parser.add_argument(
        "--updates",
        metavar="FIRST-LAST",
        help="with --metric: average each run's field over these updates only, e.g. 1-200 (the first Control task)",
    )
    parser.add_argument(
        "--best-setting",
        metavar="METHOD",
        help="print only '<env> <value>' lines: the best value of METHOD's swept parameter per env",
    )
    args = parser.parse_args()
    updates = None
    if args.updates is not None:
        updates = parse_updates(args.updates)
        if not args.metric:
            fail("--updates picks the updates that --metric averages: add --metric")
    if args.holm and not args.difference:
        fail("--holm adjusts the p-values of --difference's table: add --difference")
    if not args.scale > 0:
        fail(f"--scale must be positive, got {args.scale}")
    if args.decimals < 0:
        fail(f"--decimals must be at least 0, got {args.decimals}")
    _, custom = parse_method_specs(args.method)
    runs = load_runs(args.roots, args.include_incomplete, custom)
    if args.seeds:
        kept = set(parse_seeds(args.seeds))
        runs = [run for run in runs if run.seed in kept]
    if not runs:
        fail("no runs to aggregate under " + ", ".join(args.roots))
    if args.best_setting:
        best = best_settings(runs, args.best_setting)
        for env in ordered_envs([run for run in runs if run.env in best]):
            value, mean, seeds = best[env]
            print(f"{env} {value:g}")
            note(
                f"{env}: {args.best_setting} at {value:g} has the highest mean cumulative reward, {mean:.2f} on "
                f"seed(s) {', '.join(map(str, seeds))}, those that every value has"
            )
        return
    runs, methods = keep_methods(runs, args.methods) if args.methods else (runs, ordered_methods(runs))
    check_metrics(runs, args.metric)
    groups = group_runs(runs)
    normalized = normalized_table(runs, groups, methods, args.ours) if args.normalized else None  # may refuse: first
    print(table1(runs, groups, methods, args.scale, args.decimals, args.ours, args.baseline))
    if args.normalized:
        print("\n" + normalized)
    if args.difference:
        print("\n" + difference_table(runs, groups, methods, args.scale, args.decimals, args.ours, args.holm))
    if args.per_task:
        print("\n" + per_task_tables(runs, groups, methods, args.decimals))
    if args.scale_clips:
        print("\n" + scale_clips_table(runs, groups, methods))
    for metric in dict.fromkeys(args.metric):
        by_seed = metric_means_by_seed(groups, metric, updates)
        print("\n" + metric_table(runs, by_seed, methods, metric, updates))
        if args.difference:
            window = "" if updates is None else f" over updates {updates[0]}-{updates[1]}"
            what = f"difference of the runs' mean {metric}{window}"
            table = difference_table(runs, groups, methods, 1, args.decimals, args.ours, args.holm, by_seed, what)
            print("\n" + table)


if __name__ == "__main__":
    main()
