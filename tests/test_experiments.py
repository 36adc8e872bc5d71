"""Tests for experiments/: the aggregator's numbers on hand-made run dirs, the sweep runner's skip,
resume and start-over on tiny real control runs, the plots, and the W&B sweep config (offline).

The real runs are short (100 updates of CartPole episodes cut at 20 steps); most of their time
goes into starting Python and importing torch, so the sweep test runs its two first sweeps at once.
"""

import contextlib
import glob
import gzip
import json
import math
import os
import re
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import special, stats

from run_files import REPO, TINY, read_metrics, read_summary

EXPERIMENTS = os.path.join(REPO, "experiments")
sys.path.insert(0, EXPERIMENTS)
import aggregate  # noqa: E402
import plot  # noqa: E402
import sweep  # noqa: E402

CONTROL = "ppo_control_lifelong.py"
# The control script's tiny run less its --env-id (a sweep sets it), 50 updates a task: a sweep can stop mid-run.
ENV_AT = TINY[CONTROL].index("--env-id")
SWEEP_FLAGS = TINY[CONTROL][:ENV_AT] + TINY[CONTROL][ENV_AT + 2 :] + ["--updates-per-task", "50", "--max-episode-steps", "20"]
SWEEP_UPDATES = 100


def tool(name, *args, expect_rc=0, timeout=300):
    result = subprocess.run(
        [sys.executable, os.path.join(EXPERIMENTS, name), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )
    assert result.returncode == expect_rc, result.stdout[-3000:] + result.stderr[-3000:]
    return result


# ---------------------------------------------------------------- hand-made run dirs


def write_run(root, env, method_args, seed, returns, updates_per_task=3, completed=True, scales=None, fields=None):
    """A run dir as the control script writes it, with the given episode_return per update (and each of `fields`,
    {name: a value per update}, in the rows)."""
    run_dir = os.path.join(str(root), f"{env}-{'-'.join(map(str, method_args.values()))}-{seed}")
    os.makedirs(run_dir)
    num_tasks = math.ceil(len(returns) / updates_per_task) if completed else 2
    with open(os.path.join(run_dir, "metrics.jsonl"), "w") as f:
        for i, episode_return in enumerate(returns):
            f.write(
                json.dumps(
                    {
                        "update": i + 1,
                        "global_step": 10 * (i + 1),
                        "task": i // updates_per_task,
                        "episode_return": episode_return,
                        "episodes": int(episode_return is not None),
                        "scale": None if scales is None else scales[i],
                        "sps": 100,
                        **{name: values[i] for name, values in (fields or {}).items()},
                    }
                )
                + "\n"
            )
    args = {
        "env_id": env,
        "seed": seed,
        "num_tasks": num_tasks,
        "updates_per_task": updates_per_task,
        "activation": "leaky_relu",
        "layer_norm": False,
        "l2_init_coef": 0.0,
        "reset_on_shift": False,
        **method_args,
    }
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(
            {
                "script": "ppo_control_lifelong.py",
                "env_id": env,
                "optimizer": args["optimizer"],
                "seed": seed,
                "num_tasks": num_tasks,
                "updates_per_task": updates_per_task,
                "updates": len(returns),
                "completed": completed,
                "cumulative_reward": float(np.sum(aggregate.carried_returns([{"episode_return": r} for r in returns]))),
                "args": args,
            },
            f,
        )
    return run_dir


ADAM, TRAC, CRELU = {"optimizer": "adam"}, {"optimizer": "trac"}, {"optimizer": "adam", "activation": "crelu"}
# Cumulative rewards by hand: a null carries the previous return (0 before the first).
CARTPOLE = {
    "adam": [([10, None, 20, None, None, 5], 85), ([None, 4, 4, 8, None, 8], 32), ([6] * 6, 36)],
    "trac": [([30] * 6, 180), ([20, 40, None, 50, 20, None], 190), ([None, None, 25, 25, 25, 25], 100)],
    "crelu": [([1] * 6, 6), ([2] * 6, 12)],
}
ACROBOT = {"adam": [([-100] * 6, -600), ([-80] * 6, -480)], "trac": [([-50] * 6, -300), ([-70] * 6, -420)]}
SCALES = [1e-6, 1e-4, 1e-2, 0.02, 0.03, -0.01]


@pytest.fixture
def hand_made_runs(tmp_path):
    method_args = {"adam": ADAM, "trac": TRAC, "crelu": CRELU}
    for env, table in (("CartPole-v1", CARTPOLE), ("Acrobot-v1", ACROBOT)):
        for method, runs in table.items():
            for seed, (returns, _) in enumerate(runs, start=1):
                write_run(
                    tmp_path / "runs", env, method_args[method], seed, returns, scales=SCALES if method == "trac" else None
                )
    # Neither counted by default: an incomplete run, nor a duplicate of adam seed 1.
    write_run(tmp_path / "runs", "CartPole-v1", TRAC, 4, [1000, 1000, 1000], completed=False)
    write_run(tmp_path / "runs" / "copy", "CartPole-v1", ADAM, 1, [1000] * 6)
    return tmp_path / "runs"


def markdown_rows(text, heading):
    """The body rows of the first markdown table after `heading`, as {first cell: [cells]}."""
    lines = text[text.index(heading) :].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    header = [c.strip() for c in lines[start].strip("|").split("|")][1:]
    return header, rows


def parse_cell(text):
    """'51.00 ± 17.04 (3)' -> (51.0, 17.04, 3); '6.00 (1)' -> (6.0, nan, 1)."""
    match = re.fullmatch(r"(-?[\d.]+)(?: ± ([\d.]+))? \((\d+)\)", text)
    assert match, text
    return float(match[1]), float(match[2]) if match[2] else math.nan, int(match[3])


def welch_p_by_formula(a, b):
    # Welch's t and Welch-Satterthwaite degrees of freedom; the two-sided p of Student's t
    # through the regularized incomplete beta function: p = I_{df/(df+t^2)}(df/2, 1/2).
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    t = (np.mean(a) - np.mean(b)) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    return float(special.betainc(df / 2, 0.5, df / (df + t * t)))


def paired_by_formula(a, b):
    """(mean difference, 95% low, 95% high, two-sided p) of the paired t-test on a - b, by hand: the
    differences' mean and standard error, Student's t with n - 1 degrees of freedom."""
    d = np.subtract(a, b, dtype=float)
    n = len(d)
    mean, se = d.mean(), math.sqrt(((d - d.mean()) ** 2).sum() / (n - 1) / n)
    t, df = mean / se, n - 1
    half_width = stats.t.ppf(0.975, df) * se
    return mean, mean - half_width, mean + half_width, float(special.betainc(df / 2, 0.5, df / (df + t * t)))


def by_hand_mean_se(values):
    n = len(values)
    mean = sum(values) / n
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1) / n)


def test_aggregate_table_numbers(hand_made_runs):
    result = tool("aggregate.py", hand_made_runs, "--per-task")
    out = result.stdout
    assert "1 incomplete run(s) found; skipped" in result.stderr
    assert re.search(r"copy/CartPole-v1-adam-1 repeats CartPole-v1/adam/seed1 of .*; left out", result.stderr)

    header, rows = markdown_rows(out, "### Cumulative reward")
    assert header == ["adam", "trac", "crelu"]
    sums = {
        env: {m: [s for _, s in runs] for m, runs in table.items()}
        for env, table in (("CartPole-v1", CARTPOLE), ("Acrobot-v1", ACROBOT))
    }
    assert sums["CartPole-v1"]["adam"] == [85, 32, 36]
    for env in sums:
        for method, cell in zip(header, rows[env]):
            if method not in sums[env]:
                assert cell == "–"
                continue
            mean, se, n = parse_cell(cell)
            expected_mean, expected_se = by_hand_mean_se(sums[env][method])
            assert n == len(sums[env][method])
            assert mean == pytest.approx(expected_mean, abs=0.006) and se == pytest.approx(expected_se, abs=0.006)
    assert rows["CartPole-v1"][0] == "51.00 ± 17.04 (3)"  # (85 + 32 + 36) / 3; sqrt(871 / 3)
    assert rows["CartPole-v1"][2] == "9.00 ± 3.00 (2)"

    header, rows = markdown_rows(out, "### trac against the others")
    assert header == ["normalized improvement over adam", "p vs adam", "p vs crelu"]
    cartpole_gain = (470 / 3 - 51) / 51
    acrobot_gain = (-360 - -540) / 540
    assert rows["CartPole-v1"][0] == f"{cartpole_gain:+.1%}" == "+207.2%"
    assert rows["Acrobot-v1"][0] == "+33.3%"
    assert rows["**control** (mean over 2 envs)"][0] == f"{(cartpole_gain + acrobot_gain) / 2:+.1%}"
    # Paired by seed: trac and adam share seeds 1-3 (CartPole) and 1-2 (Acrobot); crelu has seeds 1-2,
    # so trac's seed 3 is left out of that pair.
    for env, other, column in (("CartPole-v1", "adam", 1), ("CartPole-v1", "crelu", 2), ("Acrobot-v1", "adam", 1)):
        n = len(sums[env][other])
        expected = paired_by_formula(sums[env]["trac"][:n], sums[env][other])[3]
        assert float(rows[env][column]) == pytest.approx(expected, rel=5e-3)
    assert float(rows["CartPole-v1"][2]) == pytest.approx(paired_by_formula([180, 190], [6, 12])[3], rel=5e-3)
    assert rows["Acrobot-v1"][2] == "–"  # no crelu runs there
    assert "(trac - adam) / |adam|" in out and "scipy.stats.ttest_rel" in out
    assert (
        "Here 3 of the 3 comparisons are paired (1 of them on fewer seeds than a method has: paired, 2 seeds of 3 vs 2)."
        in out
    )

    # Per task: the mean of each run's non-null returns in the task, then mean and SE over seeds.
    header, rows = markdown_rows(out, "### Mean return per task: CartPole-v1")
    assert header == ["task 1", "task 2"]
    for cell, per_seed in ((rows["adam"][0], [15, 4, 6]), (rows["adam"][1], [5, 8, 6]), (rows["trac"][1], [30, 35, 25])):
        mean, se, n = parse_cell(cell)
        expected_mean, expected_se = by_hand_mean_se(per_seed)
        assert (mean, n) == (pytest.approx(expected_mean, abs=0.006), 3) and se == pytest.approx(expected_se, abs=0.006)

    # --scale divides; --include-incomplete counts the partial run (1000 * 3 more for trac).
    _, rows = markdown_rows(
        tool("aggregate.py", hand_made_runs, "--scale", 10, "--include-incomplete").stdout, "### Cumulative reward"
    )
    assert parse_cell(rows["CartPole-v1"][0])[0] == pytest.approx(5.1, abs=0.006)
    assert parse_cell(rows["CartPole-v1"][1])[:3:2] == (pytest.approx((470 + 3000) / 4 / 10, abs=0.006), 4)


def test_aggregate_reads_gzipped_metrics_as_results_keeps_them(hand_made_runs):
    before = tool("aggregate.py", hand_made_runs).stdout
    for path in hand_made_runs.rglob("metrics.jsonl"):
        with open(path, "rb") as plain, gzip.open(str(path) + ".gz", "wb") as packed:
            packed.write(plain.read())
        path.unlink()
    assert tool("aggregate.py", hand_made_runs).stdout == before


def rewrite_metrics(run_dir, keep):
    """Rewrite a run's metrics.jsonl with the lines that keep(lines) returns."""
    path = os.path.join(run_dir, "metrics.jsonl")
    with open(path) as f:
        lines = f.readlines()
    with open(path, "w") as f:
        f.writelines(keep(lines))


def seeds_per_cell(text):
    """{(env, method): number of seeds} of the cumulative-reward table."""
    header, rows = markdown_rows(text, "### Cumulative reward")
    return {
        (env, method): parse_cell(cell)[2] for env, cells in rows.items() for method, cell in zip(header, cells) if cell != "–"
    }


def test_aggregate_leaves_out_runs_whose_summary_and_metrics_disagree(hand_made_runs):
    # What two processes writing one run dir leave: a summary that says completed at 6 updates over
    # a metrics.jsonl of 4, and one whose lines repeat an update (6 lines, but 1, 2, 3, 3, 4, 5).
    short = os.path.join(hand_made_runs, "Acrobot-v1-trac-2")
    rewrite_metrics(short, lambda lines: lines[:4])
    repeated = os.path.join(hand_made_runs, "CartPole-v1-adam-crelu-2")
    rewrite_metrics(repeated, lambda lines: lines[:3] + lines[2:5])
    result = tool("aggregate.py", hand_made_runs)
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert f"warning: {short}: summary.json says completed at 6 updates, metrics.jsonl has 4" in result.stderr
    assert f"warning: {repeated}: metrics.jsonl's line 4 is update 3, not 4" in result.stderr
    assert sum(line.endswith("; left out") and (short in line or repeated in line) for line in warnings) == 2
    assert "note: 2 run dir(s) left out, named in the warnings above" in result.stderr
    counts = seeds_per_cell(result.stdout)
    assert counts[("Acrobot-v1", "trac")] == 1 and counts[("CartPole-v1", "crelu")] == 1
    assert counts[("Acrobot-v1", "adam")] == 2 and counts[("CartPole-v1", "adam")] == 3
    # An incomplete run's metrics may run ahead of its last checkpoint's summary, not behind it.
    summary = {"completed": False, "updates": 3}
    rows = [{"update": u} for u in (1, 2, 3, 4)]
    assert aggregate.disagreement(summary, rows, "metrics.jsonl") is None
    assert (
        aggregate.disagreement(summary, rows[:2], "metrics.jsonl") == "summary.json says 3 updates, metrics.jsonl has only 2"
    )
    assert (
        aggregate.disagreement({**summary, "completed": True}, rows, "m")
        == "summary.json says completed at 3 updates, m has 4"
    )


def test_aggregate_and_plot_name_a_damaged_summary_or_metrics_file_and_go_on(hand_made_runs, tmp_path):
    broken_summary = os.path.join(hand_made_runs, "CartPole-v1-trac-2", "summary.json")
    with open(broken_summary, "w") as f:
        f.write('{"script": "ppo_control_lifelong.py", "se')  # cut off mid-write
    not_an_object = os.path.join(hand_made_runs, "Acrobot-v1-adam-2", "summary.json")
    with open(not_an_object, "w") as f:
        f.write("[1, 2]")
    truncated = os.path.join(hand_made_runs, "CartPole-v1-adam-3", "metrics.jsonl")
    with open(truncated, "rb") as plain, gzip.open(truncated + ".gz", "wb") as packed:
        packed.write(plain.read())
    os.remove(truncated)
    with open(truncated + ".gz", "r+b") as f:
        f.truncate(os.path.getsize(truncated + ".gz") // 2)
    for name, args in (("aggregate.py", []), ("plot.py", ["--out", tmp_path / "plots"])):
        result = tool(name, hand_made_runs, *args)
        assert "Traceback" not in result.stderr, result.stderr
        warnings = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
        for path in (broken_summary, not_an_object, truncated + ".gz"):
            assert sum(line.startswith(f"warning: {path} ") and line.endswith("; left out") for line in warnings) == 1, (
                path,
                result.stderr,
            )
        assert f"warning: {broken_summary} is not readable JSON (" in result.stderr
        assert f"warning: {not_an_object} holds a list, not a JSON object; left out" in result.stderr
        assert f"warning: {truncated}.gz is truncated or damaged (" in result.stderr
        assert "note: 3 run dir(s) left out" in result.stderr
    assert (tmp_path / "plots" / "returns.png").read_bytes()[:4] == b"\x89PNG"
    counts = seeds_per_cell(tool("aggregate.py", hand_made_runs).stdout)
    assert counts[("CartPole-v1", "adam")] == 2 and counts[("CartPole-v1", "trac")] == 2
    assert counts[("Acrobot-v1", "adam")] == 1 and counts[("Acrobot-v1", "trac")] == 2
    # A summary without a field the tables read is named too.
    with open(not_an_object, "w") as f:
        json.dump({"script": "ppo_control_lifelong.py", "seed": 2}, f)
    result = tool("aggregate.py", hand_made_runs)
    assert f"warning: {not_an_object} lacks completed, updates, cumulative_reward; left out" in result.stderr


def test_methods_flag_selects_and_orders_the_columns(hand_made_runs, tmp_path):
    out = tool("aggregate.py", hand_made_runs, "--methods", "crelu,adam", "--per-task").stdout
    header, rows = markdown_rows(out, "### Cumulative reward")
    assert header == ["crelu", "adam"]
    assert parse_cell(rows["CartPole-v1"][0]) == (9.0, 3.0, 2)  # crelu: 6 and 12
    assert parse_cell(rows["CartPole-v1"][1])[::2] == (pytest.approx(51.0, abs=0.006), 3)
    assert rows["Acrobot-v1"][0] == "–"
    assert "against the others" not in out  # trac left out: nothing to compare it with
    assert list(markdown_rows(out, "### Mean return per task: CartPole-v1")[1]) == ["crelu", "adam"]
    failed = tool("aggregate.py", hand_made_runs, "--methods", "adam,reset", expect_rc=2)
    assert failed.stderr.strip().splitlines()[-1] == (  # after the notes on the runs left out
        "error: --methods 'adam,reset': no runs of reset; the runs hold adam, trac, crelu"
    )
    tool("plot.py", hand_made_runs, "--methods", "trac", "--out", tmp_path / "only_trac")
    assert (tmp_path / "only_trac" / "returns.png").stat().st_size > 10_000
    assert (
        tool("plot.py", hand_made_runs, "--methods", "sgd", expect_rc=2)
        .stderr.strip()
        .splitlines()[-1]
        .startswith("error: --methods 'sgd': no runs of sgd")
    )


def test_normalized_reward_table_by_hand(hand_made_runs):
    out = tool("aggregate.py", hand_made_runs, "--normalized", "--methods", "adam,trac").stdout
    header, rows = markdown_rows(out, "### Mean normalized reward")
    assert header == ["return range", "adam", "trac", "p trac vs adam"]
    # CartPole's returns span 4 to 50 over both methods' updates (nulls carried, 0 before the first).
    low, high = 4.0, 50.0

    def score(returns):
        carried, last = [], 0.0
        for r in returns:
            last = r if r is not None else last
            carried.append((last - low) / (high - low))
        return sum(carried) / len(carried)

    expected = {m: [score(r) for r, _ in CARTPOLE[m]] for m in ("adam", "trac")}
    assert rows["CartPole-v1"][0] == "4.0 to 50.0"
    for column, method in ((1, "adam"), (2, "trac")):
        mean, se, n = parse_cell(rows["CartPole-v1"][column])
        assert n == 3 and mean == pytest.approx(np.mean(expected[method]), abs=5e-4)
        assert se == pytest.approx(np.std(expected[method], ddof=1) / math.sqrt(3), abs=5e-4)
    # Paired by seed (both have seeds 1-3), as the cumulative reward's p.
    assert float(rows["CartPole-v1"][3]) == pytest.approx(paired_by_formula(expected["trac"], expected["adam"])[3], rel=1e-2)


NUMBER = r"([+-][\d.]+)"


def test_difference_table_pairs_by_seed_by_hand(hand_made_runs):
    out = tool("aggregate.py", hand_made_runs, "--methods", "adam,trac,crelu", "--difference").stdout
    header, rows = markdown_rows(out, "### trac minus the others")
    assert header == ["trac - adam", "trac - crelu"]
    sums = {m: [s for _, s in runs] for m, runs in CARTPOLE.items()}
    # trac and adam share seeds 1-3; crelu has 1-2 only, so the pair drops trac's seed 3.
    for column, other, label in ((0, "adam", "paired, 3 seeds"), (1, "crelu", "paired, 2 seeds of 3 vs 2")):
        b = sums[other]
        difference, low, high, _ = paired_by_formula(sums["trac"][: len(b)], b)
        match = re.fullmatch(rf"{NUMBER} \[{NUMBER}, {NUMBER}\] \((.*)\)", rows["CartPole-v1"][column])
        assert match, rows["CartPole-v1"][column]
        assert float(match[1]) == pytest.approx(difference, abs=0.006)
        assert float(match[2]) == pytest.approx(low, abs=0.006)
        assert float(match[3]) == pytest.approx(high, abs=0.006)
        assert match[4] == label
    # trac - crelu on seeds 1-2: 174 and 178, mean 176, standard error 2, t(0.975, 1) = 12.706.
    assert rows["CartPole-v1"][1] == "+176.00 [+150.59, +201.41] (paired, 2 seeds of 3 vs 2)"
    assert rows["Acrobot-v1"][1] == "–"  # no crelu runs there
    assert "ttest_rel(...).confidence_interval(0.95)" in out
    # --holm: each p, raw and Holm-adjusted over the table's comparisons as one family.
    out = tool("aggregate.py", hand_made_runs, "--methods", "adam,trac,crelu", "--difference", "--holm").stdout
    header, p_rows = markdown_rows(out, "### trac against the others: p, raw (Holm-adjusted over this table's")
    assert header == ["trac vs adam", "trac vs crelu"] and p_rows["Acrobot-v1"][1] == "–"
    cells = [p_rows[env][column] for env in p_rows for column in (0, 1) if p_rows[env][column] != "–"]
    raw, adjusted = zip(*(map(float, re.fullmatch(r"(\S+) \((\S+)\)", text).groups()) for text in cells))
    assert f"over this table's {len(cells)} comparisons" in out and len(cells) >= 3
    # both printed to 3 significant digits
    assert adjusted == pytest.approx(aggregate.holm(list(raw)), rel=1e-2)
    assert min(adjusted) == pytest.approx(len(cells) * min(raw), rel=1e-2)
    assert "--holm adjusts the p-values of --difference" in tool("aggregate.py", hand_made_runs, "--holm", expect_rc=2).stderr


def welch_by_formula(a, b):
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))  # Welch-Satterthwaite
    difference, half_width = np.mean(a) - np.mean(b), stats.t.ppf(0.975, df) * math.sqrt(va + vb)
    return difference, difference - half_width, difference + half_width, welch_p_by_formula(a, b)


def test_pairing_rule_falls_back_to_welch_below_two_common_seeds():
    mine = {1: 10.0, 2: 14.0, 3: 9.0, 4: 20.0}
    # At least 2 common seeds: paired on them, the others left out.
    both = aggregate.compare(mine, {3: 4.0, 4: 11.0, 7: 100.0})
    assert (both.test, both.n_mine, both.n_theirs, both.n_common) == ("paired", 4, 3, 2)
    assert both.seeds_text() == "paired, 2 seeds of 4 vs 3"
    assert (both.difference, both.low, both.high, both.p) == pytest.approx(paired_by_formula([9, 20], [4, 11]), rel=1e-9)
    # One common seed, or none: Welch on all the seeds of each.
    for theirs in ({4: 11.0, 5: 3.0, 6: 8.0}, {5: 3.0, 6: 8.0, 7: 1.0}):
        welch = aggregate.compare(mine, theirs)
        assert welch.test == "Welch" and welch.seeds_text() == "Welch, 4 vs 3"
        expected = welch_by_formula(list(mine.values()), list(theirs.values()))
        assert (welch.difference, welch.low, welch.high, welch.p) == pytest.approx(expected, rel=1e-9)
    # Fewer than 2 seeds a side and no pair: nothing.
    none = aggregate.compare(mine, {9: 1.0})
    assert none.test is None and math.isnan(none.p)


def test_difference_and_p_fall_back_to_welch_where_seeds_differ(tmp_path):
    # CartPole: adam at seeds 1-3, trac at 3-5 (one common seed): Welch. Acrobot: seeds 1-2 of both: paired.
    adam, trac = [40.0, 10.0, 25.0], [90.0, 150.0, 120.0]
    for seed, total in zip((1, 2, 3), adam):
        write_run(tmp_path, "CartPole-v1", ADAM, seed, [total / 6] * 6)
    for seed, total in zip((3, 4, 5), trac):
        write_run(tmp_path, "CartPole-v1", TRAC, seed, [total / 6] * 6)
    for seed, (a, t) in enumerate(((-600, -300), (-480, -420)), start=1):
        write_run(tmp_path, "Acrobot-v1", ADAM, seed, [a / 6] * 6)
        write_run(tmp_path, "Acrobot-v1", TRAC, seed, [t / 6] * 6)
    out = tool("aggregate.py", tmp_path, "--difference").stdout
    _, rows = markdown_rows(out, "### trac minus the others")
    difference, low, high, p = welch_by_formula(trac, adam)
    assert rows["CartPole-v1"][0] == f"{difference:+.2f} [{low:+.2f}, {high:+.2f}] (Welch, 3 vs 3)"
    assert rows["Acrobot-v1"][0] == "+180.00 [-1344.74, +1704.74] (paired, 2 seeds)"  # 300 and 60: 180 ± 12.706 x 120
    assert "Here 1 of the 2 comparisons are paired and 1 Welch's." in out
    _, rows = markdown_rows(out, "### trac against the others")
    assert float(rows["CartPole-v1"][1]) == pytest.approx(p, rel=5e-3)
    assert float(rows["Acrobot-v1"][1]) == pytest.approx(paired_by_formula([-300, -420], [-600, -480])[3], rel=5e-3)


def test_best_setting_is_the_highest_mean_per_env(tmp_path):
    # Cumulative rewards on the seeds every value has (1 and 2): CartPole wd 0.01 (the sweep's
    # default, named plain adamw) 120 on average, wd 5 150; Acrobot wd 0.01 -300, wd 5 -390. CartPole
    # wd 5 rerun at seeds 3-5 falls to 60 over its 5 seeds, and stays the pick; Acrobot wd 15 has seed 1
    # only, so Acrobot is judged on seed 1. A better adam run is not of the family.
    for env, wd, seed, returns in [
        ("CartPole-v1", 0.01, 1, [10] * 6),
        ("CartPole-v1", 0.01, 2, [30] * 6),
        ("CartPole-v1", 5, 1, [25] * 6),
        ("CartPole-v1", 5, 2, [25] * 6),
        *[("CartPole-v1", 5, seed, [0] * 6) for seed in (3, 4, 5)],
        ("Acrobot-v1", 0.01, 1, [-50] * 6),
        ("Acrobot-v1", 0.01, 2, [-90] * 6),
        ("Acrobot-v1", 5, 1, [-60] * 6),
        ("Acrobot-v1", 5, 2, [-10] * 6),
        ("Acrobot-v1", 15, 1, [-70] * 6),
    ]:
        write_run(tmp_path / "runs", env, {"optimizer": "adam", "weight_decay": wd}, seed, returns)
    write_run(tmp_path / "runs", "CartPole-v1", ADAM, 1, [400] * 6)
    result = tool("aggregate.py", tmp_path / "runs", "--best-setting", "adamw")
    assert result.stdout.split("\n") == ["Acrobot-v1 0.01", "CartPole-v1 5", ""]
    assert (
        "CartPole-v1: adamw at 5 has the highest mean cumulative reward, 150.00 on seed(s) 1, 2, those that every value has"
    ) in result.stderr
    assert "Acrobot-v1: adamw at 0.01 has the highest mean cumulative reward, -300.00 on seed(s) 1," in result.stderr
    refused = tool("aggregate.py", tmp_path / "runs", "--best-setting", "trac", expect_rc=2)
    assert refused.stderr.strip() == (
        "error: --best-setting 'trac': not a method with a swept number "
        "(l2init, adamw, adam_lr, trac_lr, trac_eps, l2init_cchain)"
    )
    refused = tool("aggregate.py", tmp_path / "runs", "--best-setting", "trac_betas", expect_rc=2)
    assert "not a method with a swept number" in refused.stderr


def test_method_names_are_shared_between_sweep_and_aggregate():
    # Every table method, written as the sweep passes it, is recognized as itself.
    for name, flags in sweep.METHODS.items():
        flags = sweep.fill_placeholders(flags, {**sweep.METHOD_PARAMETERS, "learning_rate": 0.001})
        expected = {"adam_lr": "adam_lr-0.001", "trac_lr": "trac_lr-0.001", "trac_eps": "trac", "trac_betas": "trac"}
        assert sweep.method_of(sweep.parse_flags(flags), CONTROL) == expected.get(name, name)  # eps, betas: defaults
    # Saved args are typed and hold every arg; method args at their defaults do not matter.
    saved = {
        "optimizer": "adam",
        "activation": "leaky_relu",
        "layer_norm": False,
        "l2_init_coef": 0.0,
        "weight_decay": 0.0,
        "reset_on_shift": False,
        "plasticity_injection": False,
        "learning_rate": 0.01,
    }
    assert sweep.method_of(saved, CONTROL) == "adam"
    assert sweep.method_of({**saved, "activation": "crelu"}, CONTROL) == "crelu"
    assert sweep.method_of({**saved, "optimizer": "trac", "layer_norm": True}, CONTROL) == "trac_layernorm"
    assert sweep.method_of({**saved, "l2_init_coef": 1.0}, CONTROL) == "l2init"
    assert sweep.method_of({**saved, "l2_init_coef": 5.0}, CONTROL) == "l2init-5"
    assert (
        sweep.method_of({**saved, "layer_norm": True, "reset_on_shift": True}, CONTROL)
        == "adam+layer_norm=True+reset_on_shift=True"
    )
    assert sweep.method_of({**saved, "optimizer": "trac", "warmstart_updates": 30}, CONTROL) == "warmstart"
    assert sweep.method_of({**saved, "optimizer": "trac", "warmstart_updates": 10}, CONTROL) == "trac+warmstart_updates=10"
    assert sweep.method_of({**saved, "weight_decay": 0.01}, CONTROL) == "adamw"
    assert sweep.method_of({**saved, "weight_decay": 5.0}, CONTROL) == "adamw-5"
    assert sweep.method_of({**saved, "optimizer": "trac", "weight_decay": 5.0}, CONTROL) == "trac+weight_decay=5.0"
    assert sweep.method_of({**saved, "optimizer": "mechanic"}, CONTROL) == "mechanic"
    # TRAC's own inputs, the authors' TRAC and the frozen policy (adam at lr 0, not adam_lr-0)
    assert sweep.method_of({**saved, "optimizer": "trac", "learning_rate": 0.001}, CONTROL) == "trac_lr-0.001"
    assert sweep.method_of({**saved, "optimizer": "trac", "trac_eps": 1e-4}, CONTROL) == "trac_eps-0.0001"
    assert sweep.method_of({**saved, "optimizer": "trac", "trac_eps": 1e-12}, CONTROL) == "trac_eps-1e-12"
    assert (
        sweep.method_of({**saved, "optimizer": "trac", "trac_betas": "0.9,0.99,0.999"}, CONTROL) == "trac_betas-0.9+0.99+0.999"
    )
    assert sweep.method_of({**saved, "optimizer": "trac", "trac_betas": sweep.TRAC_BETAS}, CONTROL) == "trac"
    assert sweep.method_of({**saved, "optimizer": "trac-official"}, CONTROL) == "trac_official"
    assert sweep.method_of({**saved, "learning_rate": 0.0}, CONTROL) == "frozen"
    assert sweep.method_of({**saved, "learning_rate": 0.001}, CONTROL) == "adam_lr-0.001"
    betas = sweep.plan_run(
        "python",
        "ppo_control_lifelong.py",
        "Acrobot-v1",
        "trac_betas",
        1,
        "out",
        [],
        {},
        {**sweep.METHOD_PARAMETERS, "trac_betas": "0.9999,0.99999,0.999999"},
    )
    assert betas.run_dir == os.path.join("out", "Acrobot-v1", "trac_betas-0.9999+0.99999+0.999999", "seed1")
    assert betas.start_command[4:8] == ["--optimizer", "trac", "--trac-betas", "0.9999,0.99999,0.999999"]
    custom = {"wd": "--optimizer adam --weight-decay 0.01"}
    assert sweep.method_of({**saved, "weight_decay": 0.01}, CONTROL, custom) == "wd"
    # The sweep's run dirs carry the same names.
    parameters = {**sweep.METHOD_PARAMETERS, "l2_init_coef": 5.0}
    run = sweep.plan_run("python", "ppo_control_lifelong.py", "CartPole-v1", "l2init", 2, "out", [], {}, parameters)
    assert run.run_dir == os.path.join("out", "CartPole-v1", "l2init-5", "seed2")
    assert run.start_command[2:] == [
        "--env-id",
        "CartPole-v1",
        "--optimizer",
        "adam",
        "--l2-init-coef",
        "5.0",
        "--seed",
        "2",
        "--run-dir",
        run.run_dir,
    ]
    atari = sweep.plan_run(
        "python", "ppo_atari_lifelong.py", "Qbert+Bowling", "trac", 1, "out", ["--cuda"], {}, sweep.METHOD_PARAMETERS
    )
    assert atari.start_command[2:4] == ["--games", "Qbert,Bowling"]
    assert atari.name == "Qbert+Bowling/trac/seed1" == f"{sweep.env_label({'games': 'Qbert,Bowling'})}/trac/seed1"
    assert atari.resume_command[2:] == ["--resume", atari.run_dir, "--cuda"]


def committed_summaries():
    return sorted(glob.glob(os.path.join(REPO, "results", "**", "summary.json"), recursive=True))


def test_committed_runs_keep_their_method_names():
    # Each committed run sits in <out>/<env>/<method>/seed<k>, named by method_of when it ran: a change to
    # the method table (a new method, a new method arg) must give every one of them the same name.
    paths = committed_summaries()
    assert paths, "no committed runs under results/"
    for path in paths:
        with open(path) as f:
            summary = json.load(f)
        env, method, seed = os.path.normpath(path).split(os.sep)[-4:-1]
        args = summary["args"]
        assert (sweep.env_label(args), sweep.method_of(args, summary["script"]), f"seed{args['seed']}") == (
            env,
            method,
            seed,
        ), path


def test_learning_rate_and_mechanic_store_delta_methods_are_named_apart():
    control = {"optimizer": "adam", "env_id": "CartPole-v1", "learning_rate": 0.01, "updates_per_task": 200}
    assert sweep.method_of(control, CONTROL) == "adam"
    assert sweep.method_of({**control, "learning_rate": 0.001}, CONTROL) == "adam_lr-0.001"
    assert sweep.method_of({**control, "learning_rate": 3e-3}, CONTROL) == "adam_lr-0.003"
    # Another method at another lr is not taken for that method at its default lr: TRAC's is trac_lr.
    assert sweep.method_of({**control, "optimizer": "trac", "learning_rate": 0.001}, CONTROL) == "trac_lr-0.001"
    assert (
        sweep.method_of({**control, "optimizer": "mechanic", "learning_rate": 0.001}, CONTROL)
        == "mechanic+learning_rate=0.001"
    )
    # The vision scripts' default lr is 1e-3: their plain runs stay adam and trac.
    for script in ("ppo_procgen_lifelong.py", "ppo_atari_lifelong.py"):
        vision = {"optimizer": "adam", "env_id": "starpilot", "learning_rate": 1e-3, "steps_per_task": 100}
        assert sweep.method_of(vision, script) == "adam"
        assert sweep.method_of({**vision, "optimizer": "trac"}, script) == "trac"
        assert sweep.method_of({**vision, "learning_rate": 0.01}, script) == "adam_lr-0.01"
    # A script the table does not know has no default lr: no lr method, the rest as before.
    assert sweep.method_of({**control, "learning_rate": 0.5}, "my_fork.py") == "adam"
    # The suites' default lr is the scripts' own.
    for suite, defaults in sweep.SUITE_ARG_DEFAULTS.items():
        with open(os.path.join(REPO, f"ppo_{suite}_lifelong.py")) as f:
            written = re.search(r"\n    learning_rate: float = ([0-9.e-]+)", f.read())[1]
        assert float(written) == defaults["learning_rate"], suite
    # Mechanic storing its base iterate; committed mechanic runs predate the flag and lack it.
    mechanic = {**control, "optimizer": "mechanic"}
    assert sweep.method_of(mechanic, CONTROL) == "mechanic"
    assert sweep.method_of({**mechanic, "mechanic_store_delta": False}, CONTROL) == "mechanic"
    assert sweep.method_of({**mechanic, "mechanic_store_delta": True}, CONTROL) == "mechanic_delta"
    assert sweep.parse_flags(shlex.split(sweep.METHODS["mechanic_delta"])) == {
        "optimizer": "mechanic",
        "mechanic_store_delta": True,
    }
    # The run dirs: the lr of adam_lr from --learning-rate; an lr after "--" names the run as its summary will.
    parameters = {**sweep.METHOD_PARAMETERS, "learning_rate": 0.001}
    run = sweep.plan_run("python", CONTROL, "CartPole-v1", "adam_lr", 3, "out", [], {}, parameters)
    assert run.run_dir == os.path.join("out", "CartPole-v1", "adam_lr-0.001", "seed3")
    assert run.start_command[2:8] == ["--env-id", "CartPole-v1", "--optimizer", "adam", "--learning-rate", "0.001"]
    run = sweep.plan_run("python", CONTROL, "CartPole-v1", "trac", 1, "out", ["--learning-rate", "0.003"], {}, parameters)
    assert run.name == "CartPole-v1/trac_lr-0.003/seed1"
    run = sweep.plan_run("python", "ppo_procgen_lifelong.py", "starpilot", "adam_lr", 1, "out", [], {}, parameters)
    assert run.name == "starpilot/adam/seed1"  # 1e-3 is plain adam there
    run = sweep.plan_run("python", CONTROL, "CartPole-v1", "mechanic_delta", 1, "out", [], {}, parameters)
    assert run.name == "CartPole-v1/mechanic_delta/seed1"
    assert run.start_command[2:7] == ["--env-id", "CartPole-v1", "--optimizer", "mechanic", "--mechanic-store-delta"]
    assert sweep.METHOD_ARG_DEFAULTS["mechanic_store_delta"] is False
    assert plot.swept_setting("adam_lr-0.003") == ("adam_lr", "lr=0.003") and plot.swept_setting("adam_lr") is None


def test_learning_rate_runs_land_in_their_own_dirs_and_are_skipped_when_done(tmp_path):
    out = tmp_path / "sweep"
    flags = ["--num-tasks", "2", "--updates-per-task", "2", "--max-episode-steps", "10", "--no-cuda"]
    grids = (
        ["--methods", "adam_lr", "--learning-rate", "0.001", "--", *flags],
        ["--methods", "trac", "--", *flags, "--learning-rate", "0.003"],
    )
    for grid in grids:
        tool("sweep.py", "--script", CONTROL, "--envs", "CartPole-v1", "--seeds", "1", "--workers", 1, "--out", out, *grid)
    runs = aggregate.load_runs([str(out)])
    assert sorted((run.method, run.summary["args"]["learning_rate"]) for run in runs) == [
        ("adam_lr-0.001", 0.001),
        ("trac_lr-0.003", 0.003),
    ]
    assert sorted(path.name for path in (out / "CartPole-v1").iterdir() if path.is_dir()) == ["adam_lr-0.001", "trac_lr-0.003"]
    for grid, name in zip(grids, ("adam_lr-0.001", "trac_lr-0.003")):
        plan = tool(
            "sweep.py", "--script", CONTROL, "--envs", "CartPole-v1", "--seeds", "1", "--out", out, "--dry-run", *grid
        ).stdout
        assert plan.strip() == f"# skip CartPole-v1/{name}/seed1: completed"


def test_plots_are_pngs(hand_made_runs, tmp_path):
    assert plot.moving_average(np.array([1.0, 2.0, 3.0, 4.0]), 2).tolist() == [1.0, 1.5, 2.5, 3.5]
    mean, se = plot.mean_and_se([np.array([1.0, 3.0, 5.0]), np.array([3.0, 5.0])])
    assert mean.tolist() == [2.0, 4.0, 5.0] and se.tolist() == [1.0, 1.0, 0.0]

    result = tool("plot.py", hand_made_runs, "--out", tmp_path / "plots", "--smooth", 2)
    for name in ("returns.png", "scale.png"):
        path = tmp_path / "plots" / name
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
        width, height = struct.unpack(">II", data[16:24])
        assert width >= 600 and height >= 300, (width, height)  # two panels side by side
        assert 10_000 < len(data) < 2_000_000
        assert str(path) in result.stdout
    # A method keeps its colour whatever else is plotted beside it.
    assert plot.method_colour("trac", ["adam", "trac"]) == plot.method_colour("trac", ["trac", "crelu", "l2init-5"])
    assert len({plot.method_colour(m, list(sweep.METHODS)) for m in sweep.METHODS}) == len(sweep.METHODS)
    # The figure's one legend gives each method's seeds, per panel where they differ.
    groups = {("A", "adam"): [1, 2, 3], ("B", "adam"): [1, 2, 3], ("A", "trac"): [1, 2], ("B", "trac"): [1, 2, 3]}
    assert plot.seeds_label("adam", groups, ["A", "B"]) == "adam (n=3)"
    assert plot.seeds_label("trac", groups, ["A", "B"]) == "trac (n=2/3)"
    assert plot.seeds_label("trac", groups, ["A", "B", "C"]) == "trac (n=2/3/–)"
    # A sweep's bars share the family's colour and are labelled by value, the default one included.
    assert plot.swept_setting("adamw-0.1") == ("adamw", "wd=0.1") and plot.swept_setting("adamw") == ("adamw", "wd=0.01")
    assert plot.swept_setting("l2init-5") == ("l2init", "λ=5") and plot.swept_setting("l2init") == ("l2init", "λ=1")
    assert plot.swept_setting("trac") is None and plot.swept_setting("adam") is None
    assert plot.swept_setting("l2init-big") is None and plot.swept_setting("my-method") is None
    result = tool(
        "plot.py",
        hand_made_runs,
        "--out",
        tmp_path / "plots",
        "--bars",
        "normalized",
        "--methods",
        "adam,trac",
        "--name",
        "claim",
    )
    assert (tmp_path / "plots" / "claim-bars.png").read_bytes()[:4] == b"\x89PNG"
    assert "claim-bars.png" in result.stdout and not (tmp_path / "plots" / "claim-returns.png").exists()


def test_a_figure_of_many_methods_gives_each_its_own_colour_and_explains_n(tmp_path, monkeypatch):
    # Every table method and a 30-value l2init sweep, in one figure: more methods than the palette has colours.
    sweep_values = [round(0.1 * k, 1) for k in range(2, 32)]
    for value in sweep_values:
        write_run(tmp_path / "runs", "CartPole-v1", {**ADAM, "l2_init_coef": value}, 1, [value] * 6)
    write_run(tmp_path / "runs", "CartPole-v1", ADAM, 1, [1.0] * 6)
    write_run(tmp_path / "runs", "CartPole-v1", TRAC, 1, [2.0] * 6)
    write_run(tmp_path / "runs", "CartPole-v1", TRAC, 2, [3.0] * 6)
    runs = aggregate.load_runs([str(tmp_path / "runs")])
    methods = aggregate.ordered_methods(runs)
    assert len(methods) == 2 + len(sweep_values)
    figures = []
    monkeypatch.setattr(plot.plt, "close", figures.append)  # keep the figure to look at
    plot.plot_returns(aggregate.group_runs(runs), ["CartPole-v1"], methods, 1, str(tmp_path / "returns.png"))
    (figure,) = figures
    colours = [tuple(line.get_color()) for line in figure.axes[0].get_lines() if line.get_label() in methods]
    assert len(colours) == len(methods) and len(set(colours)) == len(colours)
    legend = figure.legends[0]
    assert legend.get_title().get_text() == plot.LEGEND_TITLE and "n = seeds" in plot.LEGEND_TITLE
    assert [text.get_text() for text in legend.get_texts()][:2] == ["adam (n=1)", "trac (n=2)"]
    # The colour pick alone, for the whole table and more sweep values than every spare colour.
    table = list(sweep.METHODS)
    many = table + [f"l2init-{k}" for k in range(2, 80)]
    colours = plot.method_colours(many)
    assert len(set(colours.values())) == len(many)
    assert all(colours[m] == plot.method_colour(m, ["adam"]) == plot.PALETTE[table.index(m)] for m in table)
    assert len(table) <= len(plot.PALETTE)  # else two table methods would share a colour in every figure
    # Beside few table methods, a sweep value takes a colour no table method owns first.
    assert plot.method_colours(["adam", "l2init-5"])["l2init-5"] == plot.PALETTE[len(table)]


@pytest.mark.skipif(
    subprocess.run(["git", "-C", REPO, "rev-parse"], capture_output=True).returncode != 0, reason="not a git checkout"
)
def test_the_plots_default_folder_is_ignored_by_git():
    assert plot.DEFAULT_OUT == "plots"
    for name in ("returns.png", "scale.png", "claim-bars.png"):
        ignored = subprocess.run(["git", "-C", REPO, "check-ignore", "-q", os.path.join(plot.DEFAULT_OUT, name)])
        assert ignored.returncode == 0, f"{plot.DEFAULT_OUT}/{name} is not ignored by git"


# ---------------------------------------------------------------- the sweep runner, for real


def sweep_args(out, seeds, *more):
    return [
        "--script",
        "ppo_control_lifelong.py",
        "--envs",
        "CartPole-v1",
        "--methods",
        "adam",
        "--seeds",
        seeds,
        "--workers",
        2,
        "--out",
        out,
        *more,
        "--",
        *SWEEP_FLAGS,
    ]


def log_headers(run_dir):
    with open(run_dir + ".log") as f:
        return [line for line in f if line.startswith("# ")]


def test_sweep_skips_completed_resumes_interrupted_starts_over_stale(tmp_path):
    out = tmp_path / "sweep"
    run_dir = {seed: str(out / "CartPole-v1" / "adam" / f"seed{seed}") for seed in (1, 2, 3)}
    # Two sweeps at once: seed 1 runs to the end; seed 2 gets Ctrl-C after its first update.
    command = [sys.executable, os.path.join(EXPERIMENTS, "sweep.py")]
    first = subprocess.Popen(
        command + list(map(str, sweep_args(out, "1"))), cwd=REPO, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    second = subprocess.Popen(
        command + list(map(str, sweep_args(out, "2"))), cwd=REPO, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    metrics = os.path.join(run_dir[2], "metrics.jsonl")
    deadline = time.time() + 120
    while not (os.path.exists(metrics) and os.path.getsize(metrics) > 0):
        assert time.time() < deadline and second.poll() is None, "seed 2 never started"
        time.sleep(0.02)
    second.send_signal(signal.SIGINT)  # the sweep alone: it forwards one SIGINT to its run
    second_out, _ = second.communicate(timeout=120)
    first_out, _ = first.communicate(timeout=120)
    assert first.returncode == 0, first_out
    assert second.returncode == 130, second_out
    assert "stopped  CartPole-v1/adam/seed2 (interrupted after update" in second_out
    interrupted = read_summary(run_dir[2])
    assert interrupted["completed"] is False and 1 <= interrupted["updates"] < SWEEP_UPDATES
    assert os.path.isfile(os.path.join(run_dir[2], "checkpoint.pt"))
    rows_before_resume = read_metrics(run_dir[2])
    assert read_summary(run_dir[1])["completed"] is True
    seed1_mtime = os.path.getmtime(os.path.join(run_dir[1], "summary.json"))
    # Seed 3: what a hard kill before the first checkpoint leaves: the summary.json written at the start, no checkpoint.pt.
    os.makedirs(run_dir[3])
    with open(os.path.join(run_dir[3], "metrics.jsonl"), "w") as f:
        f.write('{"update": 1, "task": 0, "episode_return": 99999.0}\n{"upd')
    with open(os.path.join(run_dir[3], "summary.json"), "w") as f:
        args = {"env_id": "CartPole-v1", "optimizer": "adam", "seed": 3}
        json.dump({"script": CONTROL, "completed": False, "updates": 0, "args": args}, f)

    plan = tool("sweep.py", *sweep_args(out, "1-3", "--dry-run")).stdout.splitlines()
    assert plan[0] == "# skip CartPole-v1/adam/seed1: completed"
    assert plan[1].endswith("  # resume") and shlex.split(plan[1])[2:4] == ["--resume", run_dir[2]]
    assert plan[2].endswith("  # start") and ["--seed", "3", "--run-dir", run_dir[3]] == shlex.split(plan[2])[6:10]
    assert os.path.getsize(os.path.join(run_dir[3], "metrics.jsonl")) > 0  # a dry run touches nothing

    result = tool("sweep.py", *sweep_args(out, "1-3"))
    assert "3 runs: 1 completed (skipped), 1 to resume, 1 to start" in result.stdout
    assert "CartPole-v1/adam/seed1" not in result.stdout.split("\n", 1)[1]  # never started again
    assert os.path.getmtime(os.path.join(run_dir[1], "summary.json")) == seed1_mtime
    assert len(log_headers(run_dir[1])) == 1
    headers = log_headers(run_dir[2])
    assert " start: " in headers[0] and " resume: " in headers[1] and len(headers) == 2
    assert shlex.split(headers[1].split(" resume: ")[1])[2:] == ["--resume", run_dir[2], "--no-cuda"]
    for seed in (2, 3):
        rows, summary = read_metrics(run_dir[seed]), read_summary(run_dir[seed])
        assert [row["update"] for row in rows] == list(range(1, SWEEP_UPDATES + 1))
        assert summary["completed"] is True and summary["updates"] == SWEEP_UPDATES
        assert summary["cumulative_reward"] == pytest.approx(aggregate.cumulative_reward(rows))
    assert read_metrics(run_dir[2])[: len(rows_before_resume)] == rows_before_resume
    assert max(row["episode_return"] or 0 for row in read_metrics(run_dir[3])) <= 20  # the stale line is gone

    # The real runs' saved args map back to the sweep's method.
    runs = aggregate.load_runs([str(out)])
    assert sorted((run.env, run.method, run.seed) for run in runs) == [("CartPole-v1", "adam", s) for s in (1, 2, 3)]
    assert "3/3 done, 0 failed, 0 left" in result.stdout


@pytest.mark.skipif(not os.path.exists("/proc/self/autogroup"), reason="a Linux kernel with scheduler autogroups")
def test_a_niced_sweep_gives_its_runs_its_niceness_in_their_own_sessions(tmp_path):
    # Each run is a session of its own (for the sweep's signal forwarding), hence an autogroup of its own,
    # whose nice value, not the process's, sets its share of the CPU against other sessions.
    out = tmp_path / "sweep"
    sweep_run = subprocess.Popen(
        [
            "nice",
            "-n",
            "7",
            sys.executable,
            os.path.join(EXPERIMENTS, "sweep.py"),
            *map(str, sweep_args(out, "1")),
            "--updates-per-task",
            "2",
        ],
        cwd=REPO,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    run_dir, deadline, seen = str(out / "CartPole-v1" / "adam" / "seed1").encode(), time.time() + 120, []
    # The sweep sets the run's autogroup just after starting it: watch until it reads nice 7 or the run ends.
    while sweep_run.poll() is None and not (seen and seen[-1].endswith("nice 7")) and time.time() < deadline:
        for pid in filter(str.isdigit, os.listdir("/proc")):
            with contextlib.suppress(OSError), open(f"/proc/{pid}/cmdline", "rb") as cmdline:
                if run_dir in cmdline.read():  # the run (the sweep's own command line names only --out)
                    with open(f"/proc/{pid}/autogroup") as autogroup:
                        seen.append(autogroup.read().strip())
        time.sleep(0.01)
    output, _ = sweep_run.communicate(timeout=120)
    assert sweep_run.returncode == 0, output
    assert seen and seen[-1].endswith("nice 7"), seen


def test_sweep_records_commands_and_refuses_to_reuse_runs_made_with_other_flags(tmp_path):
    out = tmp_path / "sweep"
    short = [
        "--script",
        "ppo_control_lifelong.py",
        "--envs",
        "CartPole-v1",
        "--methods",
        "adam",
        "--seeds",
        "1",
        "--workers",
        1,
        "--out",
        out,
    ]
    flags = ["--num-tasks", "2", "--updates-per-task", "2", "--max-episode-steps", "10", "--no-cuda"]
    tool("sweep.py", *short, "--", *flags)
    run_dir = out / "CartPole-v1" / "adam" / "seed1"
    recorded = json.loads((run_dir / "sweep_command.json").read_text())["command"]
    assert os.path.basename(recorded[1]) == "ppo_control_lifelong.py"
    assert recorded[2:] == ["--env-id", "CartPole-v1", "--optimizer", "adam", "--seed", "1", "--run-dir", str(run_dir), *flags]
    assert read_summary(run_dir)["updates"] == 4
    # The same grid with other flags after --: the completed run is not taken as one of it.
    other = list(flags)
    other[other.index("--num-tasks") + 1] = "3"
    refused = tool("sweep.py", *short, "--", *other, expect_rc=2)
    assert refused.stderr.count("\n") == 1 and "CartPole-v1/adam/seed1" in refused.stderr
    assert "--rerun-changed" in refused.stderr and read_summary(run_dir)["updates"] == 4
    done = tool("sweep.py", *short, "--rerun-changed", "--", *other)
    assert "1 to start" in done.stdout and read_summary(run_dir)["updates"] == 6
    assert json.loads((run_dir / "sweep_command.json").read_text())["command"][-7:-5] == ["--num-tasks", "3"]
    # The same flags again: skipped, whatever the path to the script or the dir looks like.
    again = tool("sweep.py", *short, "--", *other)
    assert "1 completed (skipped)" in again.stdout
    # collect.py copies it for committing, with no path of this machine; a sweep over the copy skips it.
    results = os.path.relpath(tmp_path / "results", REPO)
    assert "1 completed runs copied" in tool("collect.py", out, results).stdout
    copy = os.path.join(REPO, results, "CartPole-v1", "adam", "seed1")
    assert sorted(os.listdir(copy)) == ["metrics.jsonl.gz", "summary.json", "sweep_command.json"]
    summary = read_summary(copy)
    assert summary["args"]["run_dir"] == os.path.join(results, "CartPole-v1", "adam", "seed1")
    command = json.loads(open(os.path.join(copy, "sweep_command.json")).read())["command"]
    assert command[:2] == ["python", "ppo_control_lifelong.py"] and not any(part.startswith("/") for part in command)
    assert aggregate.read_metrics(os.path.join(copy, "metrics.jsonl.gz")) == read_metrics(run_dir)
    # Collecting the same sweep again finds the same bytes there: it neither counts nor rewrites them.
    for name in os.listdir(copy):
        os.utime(os.path.join(copy, name), ns=(0, 0))  # a rewrite would give it a new mtime
    again = tool("collect.py", out, results).stdout
    assert "0 completed runs copied" in again and "1 already there unchanged" in again
    assert [os.stat(os.path.join(copy, name)).st_mtime_ns for name in os.listdir(copy)] == [0, 0, 0]
    # Collecting a folder that holds the copy (a sweep folder seeded with the results) copies nothing anew.
    recollected = tool("collect.py", os.path.join(REPO, results), tmp_path / "again").stdout
    assert "0 completed runs copied" in recollected and "1 already collected and 0 not completed" in recollected
    assert not (tmp_path / "again").exists()
    over_copy = [f if f != str(out) else results for f in map(str, short)]
    assert "1 completed (skipped)" in tool("sweep.py", *over_copy, "--", *other).stdout
    # A run that fails on a bad flag shows tyro's message, not its box.
    failed = tool(
        "sweep.py",
        "--script",
        "ppo_control_lifelong.py",
        "--envs",
        "CartPole-v1",
        "--methods",
        "bad=--optimizer sgd",
        "--out",
        out,
        "--",
        "--no-cuda",
        expect_rc=1,
    )
    line = next(line for line in failed.stdout.splitlines() if "FAILED" in line)
    assert "invalid choice 'sgd' for argument '--optimizer'" in line, line


def test_sweep_bad_input_fails_at_once(tmp_path):
    for args, message in (
        (["--methods", "adam,sgd"], "unknown method 'sgd'"),
        (["--seeds", "3-x"], "--seeds '3-x'"),
        (["--methods", "trac", "mine=--optimizer trac"], "same flags"),
        (["--methods", "adam,adam_lr"], "method adam_lr needs --learning-rate (it has no default)"),
        (["--methods", "adam_lr", "--learning-rate", "-0.1"], "--learning-rate must be positive, got -0.1"),
        (["--methods", "trac", "--", "stray"], "the flags after --: expected a --flag, got 'stray'"),
    ):
        result = tool(
            "sweep.py", "--script", "ppo_control_lifelong.py", "--envs", "CartPole-v1", "--out", tmp_path, *args, expect_rc=2
        )
        assert result.stderr.count("\n") == 1 and result.stderr.startswith("error: ") and message in result.stderr
    result = tool(
        "sweep.py",
        "--script",
        "ppo_procgen_lifelong.py",
        "--envs",
        "starpilot",
        "--methods",
        "crelu",
        "--out",
        tmp_path,
        "--dry-run",
        expect_rc=2,
    )
    assert "has no --activation" in result.stderr
    assert not os.listdir(tmp_path)


def test_a_second_copy_of_a_running_sweep_leaves_the_live_run_alone(tmp_path):
    # The same command twice: the second finds the run dir locked by the first's run and touches nothing
    # (its stale-file clean-up used to delete the live run's files first).
    out = tmp_path / "sweep"
    run_dir = out / "CartPole-v1" / "adam" / "seed1"
    args = [
        "--script",
        CONTROL,
        "--envs",
        "CartPole-v1",
        "--methods",
        "adam",
        "--seeds",
        "1",
        "--out",
        out,
        "--",
        "--num-tasks",
        "2",
        "--updates-per-task",
        "5000",
        "--max-episode-steps",
        "20",
        "--no-cuda",
    ]
    first = subprocess.Popen(
        [sys.executable, os.path.join(EXPERIMENTS, "sweep.py"), *map(str, args)],
        cwd=REPO,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    deadline = time.time() + 120
    while not ((run_dir / "metrics.jsonl").exists() and (run_dir / "metrics.jsonl").stat().st_size > 0):
        assert time.time() < deadline and first.poll() is None, "the run never started"
        time.sleep(0.02)
    second = tool("sweep.py", *args, expect_rc=1).stdout
    assert "FAILED   CartPole-v1/adam/seed1 (its run dir is in use by another process: left as it is)" in second
    assert (run_dir / "metrics.jsonl").exists() and (run_dir / "summary.json").exists()
    first.send_signal(signal.SIGINT)
    first_out, _ = first.communicate(timeout=120)
    assert first.returncode == 130 and "stopped  CartPole-v1/adam/seed1" in first_out, first_out
    rows, summary = read_metrics(run_dir), read_summary(run_dir)
    assert [row["update"] for row in rows] == list(range(1, summary["updates"] + 1)) and len(rows) > 1
    assert (run_dir / "checkpoint.pt").exists() and summary["completed"] is False


def test_flags_after_the_dashes_that_the_grid_sets_are_refused(tmp_path):
    grid = [
        "--script",
        CONTROL,
        "--envs",
        "CartPole-v1",
        "--methods",
        "adam,adam_lr",
        "--learning-rate",
        "0.001",
        "--seeds",
        "1-2",
        "--out",
        tmp_path / "out",
        "--dry-run",
        "--",
    ]
    for flags, name in (
        (["--seed", "5"], "--seed"),
        (["--env-id", "Acrobot-v1"], "--env-id"),
        (["--run-dir", tmp_path / "x"], "--run-dir"),
        (["--optimizer", "trac"], "--optimizer"),
        (["--learning-rate=0.1"], "--learning-rate"),
        (["--resume", tmp_path], "--resume"),
    ):
        result = tool("sweep.py", *grid, *flags, expect_rc=2)
        assert result.stdout == "" and result.stderr.count("\n") == 1, result.stderr
        assert result.stderr.startswith(f"error: {name} after -- is set by the grid itself (method adam"), result.stderr
    # A flag that the grid leaves alone still goes to every run.
    plan = tool("sweep.py", *grid[:5], "adam", *grid[8:], "--learning-rate", "0.001").stdout.splitlines()
    assert len(plan) == 2 and all(
        "adam_lr-0.001" in line and line.split("  #")[0].endswith("--learning-rate 0.001") for line in plan
    ), plan
    assert not (tmp_path / "out").exists()


def test_collect_refuses_to_replace_another_copy_of_a_run(tmp_path):
    src = tmp_path / "src"
    write_run(src, "CartPole-v1", ADAM, 1, [10, 20, 30])
    assert "1 completed runs copied" in tool("collect.py", src, tmp_path / "dst").stdout
    copy = next((tmp_path / "dst").iterdir())
    before = {path.name: path.read_bytes() for path in copy.iterdir()}
    # The run made again with other numbers, and a second run beside it: nothing is copied.
    run_dir = next(src.iterdir())
    summary = read_summary(run_dir)
    (run_dir / "summary.json").write_text(json.dumps({**summary, "cumulative_reward": 1.0}))
    write_run(src, "CartPole-v1", ADAM, 2, [1, 2, 3])
    result = tool("collect.py", src, tmp_path / "dst", expect_rc=2)
    assert result.stdout == "" and result.stderr == (
        f"error: {copy} already holds another copy of a run than {run_dir}: nothing copied; move it away to replace it"
        " (or --replace-reproduced, if this is a rerun of it)\n"
    )
    assert {path.name: path.read_bytes() for path in copy.iterdir()} == before
    assert sorted(path.name for path in (tmp_path / "dst").iterdir()) == [copy.name]
    # --replace-reproduced: a rerun whose rows hold every old field with the same value (its sps aside, a diagnostic
    # added) replaces the copy; one with an old field changed is still refused, and nothing is copied then.
    shutil.rmtree(src / next(p.name for p in src.iterdir() if p.name.endswith("-2")))
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    rerun = [{**row, "sps": 7, "grad_norm": 0.5} for row in rows]
    (run_dir / "summary.json").write_text(json.dumps({**summary, "wall_time_s": 99.0}))
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rerun))
    changed = [{**rerun[0], "episode_return": 11}, *rerun[1:]]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in changed))
    result = tool("collect.py", src, tmp_path / "dst", "--replace-reproduced", expect_rc=2)
    assert result.stderr.startswith(f"error: {copy} already holds another copy") and "(or --replace" not in result.stderr
    assert {path.name: path.read_bytes() for path in copy.iterdir()} == before
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rerun))
    result = tool("collect.py", src, tmp_path / "dst", "--replace-reproduced")
    assert "0 completed runs copied into" in result.stdout and "(1 more replaced the copies they reproduce)" in result.stdout
    with gzip.open(copy / "metrics.jsonl.gz", "rt") as f:
        assert [json.loads(line) for line in f] == rerun
    assert read_summary(copy)["wall_time_s"] == 99.0  # the rerun's summary, too


@pytest.mark.parametrize(
    "returns, reason", [([None] * 6, "its runs have no finished episode"), ([5] * 6, "every episode_return of its runs is 5")]
)
def test_normalized_names_the_env_that_cannot_be_normalized(hand_made_runs, returns, reason):
    for method_args, seed in ((ADAM, 1), (TRAC, 1)):
        write_run(hand_made_runs / "pendulum", "Pendulum-v1", method_args, seed, returns)
    result = tool("aggregate.py", hand_made_runs, "--normalized", "--methods", "adam,trac", expect_rc=2)
    # (the notes before it are the hand-made tree's: an incomplete run and a repeated one, left out)
    assert result.stdout == "" and "Traceback" not in result.stderr and "Warning" not in result.stderr
    assert result.stderr.splitlines()[-1] == f"error: Pendulum-v1 cannot be normalized: {reason}", result.stderr


# ---------------------------------------------------------------- W&B sweep, offline


def test_wandb_sweep_config_and_entry_point(tmp_path):
    from wandb.sdk.launch.sweeps.utils import create_sweep_command_args, load_sweep_config

    out, config_path = tmp_path / "runs", tmp_path / "sweep.yaml"
    tool(
        "wandb_sweep.py",
        "--script",
        "ppo_control_lifelong.py",
        "--envs",
        "CartPole-v1,Acrobot-v1",
        "--methods",
        "adam,trac,l2init",
        "wd=--optimizer adam --weight-decay 0.01",
        "--seeds",
        "1-3",
        "--l2-init-coef",
        5,
        "--out",
        out,
        "--project",
        "proj",
        "--config",
        config_path,
        "--",
        "--num-tasks",
        "2",
        "--no-cuda",
    )
    config = yaml.safe_load(config_path.read_text())
    assert config == load_sweep_config(str(config_path))  # what `wandb sweep` reads
    assert (config["method"], config["program"], config["project"]) == ("grid", "experiments/wandb_run.py", "proj")
    assert config["command"] == ["${env}", "${interpreter}", "${program}", "${args}"]
    parameters = config["parameters"]
    assert parameters["env"] == {"values": ["CartPole-v1", "Acrobot-v1"]}
    assert parameters["method"] == {"values": ["adam", "trac", "l2init", "wd"]}
    assert parameters["seed"] == {"values": [1, 2, 3]}
    assert parameters["script"] == {"value": "ppo_control_lifelong.py"}
    assert parameters["extra"] == {"value": "--num-tasks 2 --no-cuda"}
    assert json.loads(parameters["define"]["value"]) == {"wd": "--optimizer adam --weight-decay 0.01"}
    assert math.prod(len(p["values"]) for p in parameters.values() if "values" in p) == 24

    def agent_command(point):
        # The agent's expansion of the command macros for one grid point (wandb_agent.py).
        args = {name: {"value": spec["value"]} for name, spec in parameters.items() if "value" in spec}
        args.update({name: {"value": value} for name, value in point.items()})
        macros = {
            **create_sweep_command_args({"args": args}),
            "interpreter": [sys.executable],
            "program": [config["program"]],
            "env": ["/usr/bin/env"],
        }
        return [part for item in config["command"] for part in macros[item[2:-1]]]

    def entry_point(point):
        result = subprocess.run(agent_command(point) + ["--dry-run"], capture_output=True, text=True, cwd=REPO, timeout=60)
        assert result.returncode == 0, result.stderr
        return result.stdout.strip()

    printed = entry_point({"env": "Acrobot-v1", "method": "l2init", "seed": 2})
    state, name, command = re.fullmatch(r"(\w+) (\S+): (.*)", printed).groups()
    run_dir = str(out / "Acrobot-v1" / "l2init-5" / "seed2")
    assert (state, name) == ("start", "Acrobot-v1/l2init-5/seed2")
    assert shlex.split(command)[1:] == [
        "ppo_control_lifelong.py",
        "--env-id",
        "Acrobot-v1",
        "--optimizer",
        "adam",
        "--l2-init-coef",
        "5.0",
        "--seed",
        "2",
        "--run-dir",
        run_dir,
        "--num-tasks",
        "2",
        "--no-cuda",
        "--track",
        "--wandb-project-name",
        "proj",
    ]
    assert "--weight-decay 0.01 --seed 1" in entry_point({"env": "CartPole-v1", "method": "wd", "seed": 1})
    assert not os.path.exists(out)  # dry runs create nothing

    # Skip and resume as sweep.py does.
    completed = write_run(tmp_path, "CartPole-v1", TRAC, 3, [1.0] * 6)
    os.makedirs(out / "CartPole-v1" / "trac")
    os.replace(completed, out / "CartPole-v1" / "trac" / "seed3")
    assert entry_point({"env": "CartPole-v1", "method": "trac", "seed": 3}).startswith("skip CartPole-v1/trac/seed3")
    os.makedirs(out / "CartPole-v1" / "adam" / "seed1")
    (out / "CartPole-v1" / "adam" / "seed1" / "checkpoint.pt").write_bytes(b"")
    printed = entry_point({"env": "CartPole-v1", "method": "adam", "seed": 1})
    assert printed.startswith("resume CartPole-v1/adam/seed1: ")
    assert shlex.split(printed.split(": ", 1)[1])[2:] == ["--resume", str(out / "CartPole-v1" / "adam" / "seed1"), "--no-cuda"]


def test_flags_of_several_values_and_runs_whose_args_hold_a_list_are_named(monkeypatch):
    # tyro's tuple and list fields take several tokens: --betas 0.9 0.99
    assert sweep.parse_flags(["--betas", "0.9", "0.99", "--layer-norm", "--lr=3", "--no-cuda"]) == {
        "betas": ["0.9", "0.99"],
        "layer_norm": True,
        "lr": "3",
        "cuda": False,
    }
    names, custom = sweep.parse_method_specs(["short=--optimizer trac --betas 0.9 0.99"])
    assert names == ["short"] and custom["short"] == "--optimizer trac --betas 0.9 0.99"
    saved = {"optimizer": "trac", "learning_rate": 0.01, "betas": [0.9, 0.99]}  # as summary.json holds it
    assert sweep.method_of(saved, CONTROL, custom) == "short"
    assert sweep.method_of({**saved, "betas": [0.9, 0.999]}, CONTROL, custom) == "trac"  # not the custom method
    # a method arg that holds a list is named by its values, joined with +
    monkeypatch.setitem(sweep.METHOD_ARG_DEFAULTS, "betas", [0.9, 0.99])
    assert sweep.method_of({**saved, "betas": [0.5, 0.6]}, CONTROL) == "trac+betas=0.5+0.6"
    assert sweep.method_of(saved, CONTROL) == "trac"


def test_seeds_flag_keeps_only_those_seeds(hand_made_runs):
    # A held-out check scores a method on seeds that did not pick it: --seeds keeps those runs only.
    counts = seeds_per_cell(tool("aggregate.py", hand_made_runs, "--seeds", "2-3").stdout)
    assert counts[("CartPole-v1", "adam")] == 2 and counts[("CartPole-v1", "trac")] == 2
    assert counts[("CartPole-v1", "crelu")] == 1 and counts[("Acrobot-v1", "adam")] == 1
    out = tool("aggregate.py", hand_made_runs, "--seeds", "3", "--scale", "1", "--decimals", "0").stdout
    assert markdown_rows(out, "### Cumulative reward")[1]["CartPole-v1"][:2] == ["36 (1)", "100 (1)"]  # adam, trac seed 3
    refused = tool("aggregate.py", hand_made_runs, "--seeds", "x", expect_rc=2)
    assert "--seeds 'x': write seeds like 1-5 or 1,3,8" in refused.stderr


def test_reference_runs_compare_sees_a_changed_number_and_ignores_timing(tmp_path):
    import reference_runs

    rows = [{"update": 1, "episode_return": 10.0, "sps": 100}, {"update": 2, "episode_return": 12.5, "sps": 90}]
    for root, rows_of_root in (("before", rows), ("same", [{**r, "sps": 7} for r in rows])):
        for name in reference_runs.RUNS:
            (tmp_path / root / name).mkdir(parents=True)
            (tmp_path / root / name / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows_of_root))
    shutil.copytree(tmp_path / "same", tmp_path / "moved")
    changed = tmp_path / "moved" / "control-trac" / "metrics.jsonl"
    changed.write_text(changed.read_text().replace("12.5", "12.500001"))
    assert reference_runs.compare(str(tmp_path / "before"), str(tmp_path / "same"))  # sps differs only
    assert not reference_runs.compare(str(tmp_path / "before"), str(tmp_path / "moved"))
    result = tool("reference_runs.py", "--compare", tmp_path / "before", tmp_path / "moved", expect_rc=1)
    assert "control-trac: DIFFERENT (2 vs 2 rows; first difference: row, field (1, 'episode_return'))" in result.stdout
    assert result.stdout.count("SAME") == len(reference_runs.RUNS) - 1
    # A field that only the new runs log (a new diagnostic) is named, not a difference; a field they lost is one.
    shutil.copytree(tmp_path / "same", tmp_path / "grown")
    grown = tmp_path / "grown" / "procgen-adam" / "metrics.jsonl"
    grown.write_text("".join(json.dumps({**r, "grad_norm": 0.5}) + "\n" for r in rows))
    result = tool("reference_runs.py", "--compare", tmp_path / "before", tmp_path / "grown")
    assert "procgen-adam: SAME (2 rows; new fields: grad_norm)" in result.stdout
    assert not reference_runs.compare(str(tmp_path / "grown"), str(tmp_path / "before"))


def test_reference_runs_compare_grids_pairs_runs_by_env_method_and_seed(tmp_path):
    returns = [10.0, 20.0, 30.0]
    for seed in (1, 2):
        write_run(tmp_path / "old", "CartPole-v1", {"optimizer": "adam"}, seed, returns)
        write_run(tmp_path / "old", "CartPole-v1", {"optimizer": "trac"}, seed, [1.0, 2.0, 3.0], scales=[0.1] * 3)
    # The rerun: seed 2 of adam and seed 1 of trac, with a new diagnostic; trac's last return moved.
    write_run(tmp_path / "new", "CartPole-v1", {"optimizer": "adam"}, 2, returns, fields={"grad_norm": [1.0] * 3})
    write_run(tmp_path / "new", "CartPole-v1", {"optimizer": "trac"}, 1, [1.0, 2.0, 3.5], scales=[0.1] * 3)
    result = tool("reference_runs.py", "--compare-grids", tmp_path / "old", tmp_path / "new", expect_rc=1)
    assert "CartPole-v1/adam/seed2: SAME (3 rows; new fields: grad_norm)" in result.stdout
    assert (
        "CartPole-v1/trac/seed1: DIFFERENT (3 vs 3 rows; first difference: row, field (2, 'episode_return'))" in result.stdout
    )
    assert result.stdout.count("CartPole-v1/") == 2  # the old runs that were not rerun are not listed
    write_run(tmp_path / "more", "Acrobot-v1", {"optimizer": "adam"}, 1, returns)
    result = tool("reference_runs.py", "--compare-grids", tmp_path / "old", tmp_path / "more", expect_rc=1)
    assert "Acrobot-v1/adam/seed1: MISSING from" in result.stdout
    shutil.rmtree(tmp_path / "new" / "CartPole-v1-trac-1")  # without the moved run, the rerun reproduces the old one
    assert tool("reference_runs.py", "--compare-grids", tmp_path / "old", tmp_path / "new").returncode == 0


def test_reset_split_splits_each_seed_at_the_others_first_update_at_zero_by_hand(tmp_path):
    # Seeds 1-2: the other's S first ends an update <= 0 at update 3 and 5 (it rises again after); seeds 3-4: never.
    # Other minus ours per update: before it +2 and +1, from it on +10 and +20.
    official = {"optimizer": "trac-official"}
    seeds = {
        1: ([10] * 6, [12, 12, 20, 20, 20, 20], [0.1, 0.1, -1e-8, 0.0, 0.1, 0.1]),
        2: ([5] * 6, [6, 6, 6, 6, 25, 25], [0.1, 0.1, 0.1, 0.1, 0.0, 0.2]),
        3: ([30] * 6, [20] * 6, [0.1] * 6),
        4: ([30] * 6, [25] * 6, [0.1] * 6),
    }
    for seed, (ours, other, scales) in seeds.items():
        write_run(tmp_path, "CartPole-v1", TRAC, seed, ours, scales=[0.05] * 6)
        write_run(tmp_path, "CartPole-v1", official, seed, other, scales=scales)
    out = tool("reset_split.py", tmp_path, "--scale", 1, "--decimals", 0).stdout
    assert "| 1 | 60 | 104 | -44 | 33.33 | 3 | 2.0 | 10.0 |" in out, out
    assert "| 2 | 30 | 74 | -44 | 16.67 | 5 | 1.0 | 20.0 |" in out, out
    assert "| 3 | 180 | 120 | +60 | 0.00 | – | – | – |" in out, out

    def paired(values, decimals):
        test = stats.ttest_1samp(values, 0.0)
        low, high = test.confidence_interval(0.95)
        return f"{np.mean(values):+.{decimals}f} [{low:+.{decimals}f}, {high:+.{decimals}f}], p {test.pvalue:.2g}"

    assert f"over the 2 seeds where it happens: {paired([10, 20], 1)}, above 0 at 2 of 2" in out, out
    assert f"the same before that update: {paired([2, 1], 1)}, above 0 at 2 of 2" in out, out
    assert f"never ends an update at or below 0: {paired([60, 30], 0)}, above 0 at 2 of 2" in out, out
    # No scale_clips in these runs: the share of updates ending at S <= 0 stands in for the share of steps.
    rho = stats.spearmanr([2 / 6, 1 / 6, 0, 0], [-44, -44, 60, 30])
    assert f"over 4 seeds: {rho.statistic:.2f} (p {rho.pvalue:.2g})" in out, out
    # Bad input fails in one line: a method without S to split at, a method without runs, a scale of 0.
    write_run(tmp_path, "CartPole-v1", ADAM, 1, [1] * 6)
    assert "CartPole-v1: adam's runs log no scale S" in tool("reset_split.py", tmp_path, "--other", "adam", expect_rc=2).stderr
    error = tool("reset_split.py", tmp_path, "--other", "crelu", expect_rc=2).stderr
    assert "no env has runs of both trac and crelu" in error, error
    assert "--scale must be positive" in tool("reset_split.py", tmp_path, "--scale", 0, expect_rc=2).stderr


def test_scale_clips_table_counts_steps_updates_and_the_absorbing_reset_by_hand(tmp_path):
    # Control: 5 epochs x ceil(batch / 32) steps an update. Run a: S at 0 after updates 2 and 4 to the end
    # (stuck from update 4); 3 + 10 of its 5 + 10 + 5 + 10 + 5 steps counted. Run b: S never at 0, nothing counted.
    args = {"update_epochs": 5, "minibatch_size": 32}
    batches, scales_a, clips_a = [32, 64, 32, 64, 40], [0.5, 0.0, 0.2, -1e-8, 0.0], [0, 3, 0, 10, 0]

    def make(scales, clips):
        rows = [
            {"update": u + 1, "batch_size": b, "scale": s, "scale_clips": c}
            for u, (b, s, c) in enumerate(zip(batches, scales, clips))
        ]
        return aggregate.Run("x", {"args": args}, rows, "control", "CartPole-v1", "trac", 1)

    a, b = aggregate.scale_stats(make(scales_a, clips_a)), aggregate.scale_stats(make([0.1] * 5, [0] * 5))
    assert a == {"clipped_share": 13 / 40, "zero_share": 3 / 5, "stuck_from": 4, "median": 0.0}
    assert b == {"clipped_share": 0.0, "zero_share": 0.0, "stuck_from": None, "median": 0.1}
    # Without scale_clips (runs made before it was logged) the share of steps is unknown; without S, no stats.
    old = make(scales_a, clips_a)
    old.rows = [{k: v for k, v in row.items() if k != "scale_clips"} for row in old.rows]
    assert aggregate.scale_stats(old) == {"clipped_share": None, "zero_share": 3 / 5, "stuck_from": 4, "median": 0.0}
    adam = make([None] * 5, [None] * 5)
    assert aggregate.scale_stats(adam) is None
    # Procgen and Atari: epochs x --num-minibatches steps an update, whatever the batch.
    assert aggregate.optimizer_steps({"batch_size": 999}, {"update_epochs": 3, "num_minibatches": 8}) == 24
    groups = {("CartPole-v1", "trac"): [make(scales_a, clips_a), make([0.1] * 5, [0] * 5)]}
    table = aggregate.scale_clips_table(list(groups.values())[0], groups, ["trac"])
    row = table.splitlines()[-1]
    assert (
        row == "| CartPole-v1 | trac | 16.25 ± 16.25 (2) | 1 of 2 | 30.00 ± 30.00 (2) | 1 of 2 (updates 4) | 0.05 [0, 0.1] |"
    ), row


def test_empty_methods_and_methods_that_name_a_folder_outside_out_or_set_the_seed_are_refused(tmp_path):
    for methods, message in (
        ("", "error: --methods gives no method"),
        (" , ", "error: --methods gives no method"),
        ("..=--optimizer trac", "error: custom method '..': its name names its runs' folder"),
        (".=--optimizer trac", "error: custom method '.': its name names its runs' folder"),
        ("x=--optimizer adam --seed 4", "error: custom method 'x' sets --seed, which the grid sets itself"),
        ("x=--env-id Acrobot-v1", "error: custom method 'x' sets --env-id, which the grid sets itself"),
        ("x=--run-dir /tmp/elsewhere", "error: custom method 'x' sets --run-dir, which the grid sets itself"),
    ):
        for name, more in (("sweep.py", []), ("wandb_sweep.py", ["--config", tmp_path / "sweep.yaml"])):
            grid = ["--script", CONTROL, "--envs", "CartPole-v1", "--methods", methods, "--out", tmp_path / "out", *more]
            result = tool(name, *grid, expect_rc=2)
            assert result.stderr.count("\n") == 1 and result.stderr.startswith(message), (name, methods, result.stderr)
            assert result.stdout == ""
    # An env or a method's value that names another folder than <out>/<env>/<method>/seed<k> is refused as well.
    for envs, more in (("..", []), ("/tmp/x", []), ("CartPole-v1", ["--methods", "trac_betas", "--trac-betas", "0.9/../.."])):
        grid = ["--script", CONTROL, "--envs", envs, *more, "--out", tmp_path / "out", "--dry-run"]
        result = tool("sweep.py", *grid, expect_rc=2)
        assert result.stderr.count("\n") == 1 and "its run dir would not be" in result.stderr, (envs, result.stderr)
    # wandb_run.py takes its custom methods from --define: the same rule.
    point = ["--script", CONTROL, "--env", "CartPole-v1", "--seed", 1, "--out", tmp_path / "out", "--dry-run"]
    for flags, message in (
        (["--method", "..", "--define", '{"..": "--optimizer trac"}'], "error: custom method '..': its name names"),
        (["--method", "x", "--define", '{"x": "--seed 4"}'], "error: custom method 'x' sets --seed"),
    ):
        result = tool("wandb_run.py", *point, *flags, expect_rc=2)
        assert result.stderr.count("\n") == 1 and result.stderr.startswith(message), (flags, result.stderr)
    assert not (tmp_path / "out").exists() and not (tmp_path / "sweep.yaml").exists()


def test_wandb_run_refuses_a_define_or_extra_that_it_cannot_read_in_one_line(tmp_path):
    point = ["--script", CONTROL, "--env", "CartPole-v1", "--seed", 1, "--out", tmp_path / "out", "--dry-run"]
    for flags, message in (
        (["--method", "trac", "--define", "[1, 2]"], "error: --define must be a JSON object of custom methods"),
        (["--method", "x", "--define", '{"x": 5}'], "error: --define must be a JSON object of custom methods"),
        (["--method", "trac", "--extra", "--exp-name 'unbalanced"], 'error: --extra "--exp-name \'unbalanced": No closing'),
    ):
        result = tool("wandb_run.py", *point, *flags, expect_rc=2)
        assert result.stderr.count("\n") == 1 and result.stderr.startswith(message), (flags, result.stderr)
        assert "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()


def grid_run(out, seed=1, method="adam"):
    """The sweep's plan for one run of the short sweep grid (SWEEP_FLAGS after --)."""
    parameters = dict(sweep.METHOD_PARAMETERS)
    script = os.path.join(REPO, CONTROL)
    return sweep.plan_run(sys.executable, script, "CartPole-v1", method, seed, str(out), SWEEP_FLAGS, {}, parameters)


def file_bytes(root):
    return {
        path: open(path, "rb").read()
        for path in glob.glob(os.path.join(str(root), "**"), recursive=True)
        if os.path.isfile(path)
    }


def test_a_sweep_leaves_alone_a_run_that_the_script_would_refuse_to_touch(tmp_path):
    # A completed --checkpoint-every 0 run of this grid, started by the sweep, whose summary.json was deleted: the
    # script's --resume refuses it, and the same sweep again used to delete its metrics.jsonl and start it over.
    out = tmp_path / "sweep"
    run = grid_run(out)
    os.makedirs(run.run_dir)
    sweep.record_command(run)
    with open(os.path.join(run.run_dir, "metrics.jsonl"), "w") as f:
        f.writelines(json.dumps({"update": u, "episode_return": 9.0}) + "\n" for u in range(1, SWEEP_UPDATES + 1))
    before = file_bytes(out)
    plan = tool("sweep.py", *sweep_args(out, "1", "--dry-run")).stdout
    assert plan.startswith("# conflict CartPole-v1/adam/seed1: ") and "no readable summary.json" in plan, plan
    result = tool("sweep.py", *sweep_args(out, "1"), expect_rc=1)
    assert result.stderr.count("\n") == 1 and result.stderr.startswith(f"error: {run.run_dir} holds metrics.jsonl but")
    assert "0 to start, 1 in conflict" in result.stdout
    assert file_bytes(out) == before
    # The same with a summary.json that cannot be read; a run dir made by hand is no different.
    with open(os.path.join(run.run_dir, "summary.json"), "w") as f:
        f.write('{"completed": tr')
    os.remove(os.path.join(run.run_dir, sweep.COMMAND_FILE))
    before = file_bytes(out)
    assert "metrics.jsonl and summary.json but no readable" in tool("sweep.py", *sweep_args(out, "1"), expect_rc=1).stderr
    point = ["--script", CONTROL, "--env", "CartPole-v1", "--method", "adam", "--seed", 1, "--out", out]
    result = tool("wandb_run.py", *point, "--extra", shlex.join(SWEEP_FLAGS), expect_rc=2)  # a W&B agent's run: the same
    assert result.stderr.startswith(f"error: {run.run_dir} holds metrics.jsonl and") and result.stderr.count("\n") == 1
    assert file_bytes(out) == before
    # Under the run dir's lock the sweep looks again (the dir may have changed since it planned): still left alone.
    shutil.rmtree(run.run_dir)
    os.makedirs(run.run_dir)

    def plant(*args):  # a run's files land between the plan and the start
        with open(os.path.join(run.run_dir, "metrics.jsonl"), "w") as f:
            f.write('{"update": 1}\n')
        return real_lock(*args)

    real_lock, sweep.lock_run_dir = sweep.lock_run_dir, plant
    try:
        code = sweep.run_pool([(run, "start")], 1, os.environ, 1, 0)
    finally:
        sweep.lock_run_dir = real_lock
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    assert code == 1 and open(os.path.join(run.run_dir, "metrics.jsonl")).read() == '{"update": 1}\n'
    assert sorted(os.listdir(run.run_dir)) == ["metrics.jsonl"]
    # An empty metrics.jsonl alone (a run killed as it opened it) holds nothing to lose: that run is started over.
    with open(os.path.join(run.run_dir, "metrics.jsonl"), "w"):
        pass
    assert sweep.run_state(run) == ("start", None)
    with open(os.path.join(run.run_dir, "metrics.jsonl"), "w") as f:
        f.write("\n")
    assert sweep.run_state(run)[0] == "conflict"


def test_no_tool_writes_over_a_file_it_did_not_make(tmp_path, hand_made_runs):
    # wandb_sweep.py --config runs/x/summary.json wrote YAML over that run's summary.
    summary = glob.glob(str(hand_made_runs / "*" / "summary.json"))[0]
    before = open(summary, "rb").read()
    sweep_grid = ["--script", CONTROL, "--envs", "CartPole-v1", "--methods", "adam"]
    result = tool("wandb_sweep.py", *sweep_grid, "--config", summary, expect_rc=2)
    assert result.stderr == (
        f"error: --config {summary} exists and was not written by wandb_sweep.py: it is left as it is; name a new file\n"
    )
    assert open(summary, "rb").read() == before
    result = tool("wandb_sweep.py", *sweep_grid, "--config", tmp_path, expect_rc=2)
    assert result.stderr == f"error: --config {tmp_path} is a folder: name the file to write\n"
    config = tmp_path / "sweep.yaml"
    tool("wandb_sweep.py", *sweep_grid, "--config", config)
    tool("wandb_sweep.py", *sweep_grid, "--seeds", "1-2", "--config", config)  # its own config: rewritten
    assert "--seeds 1-2" in config.read_text().splitlines()[0]

    # plot.py writes over a figure that matplotlib wrote, never over another file or a folder.
    figures = tmp_path / "figures"
    tool("plot.py", hand_made_runs, "--out", figures)
    tool("plot.py", hand_made_runs, "--out", figures)  # its own figures: redrawn
    (figures / "returns.png").write_bytes(b"a photo\n")
    result = tool("plot.py", hand_made_runs, "--out", figures, expect_rc=2)
    assert result.stderr.startswith(f"error: {figures / 'returns.png'} exists and is not a figure that matplotlib wrote")
    assert result.stderr.count("\n") == 1
    assert (figures / "returns.png").read_bytes() == b"a photo\n"
    (figures / "returns.png").unlink()
    (figures / "returns.png").mkdir()
    assert "is a folder, where the figure would go" in tool("plot.py", hand_made_runs, "--out", figures, expect_rc=2).stderr


@pytest.fixture
def unwritable_dir(tmp_path):
    """A folder that exists and takes no new file: a read-only one, or (for root, whom modes do not stop) /sys."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        (folder / "probe").mkdir()
    except OSError:
        yield folder
        folder.chmod(0o755)
        return
    (folder / "probe").rmdir()
    folder.chmod(0o755)
    try:
        os.rmdir(tempfile.mkdtemp(dir="/sys"))
    except OSError:
        yield Path("/sys")
        return
    pytest.skip("no folder here refuses new files")


def test_output_paths_that_are_files_or_read_only_are_refused_in_one_line(tmp_path, hand_made_runs, unwritable_dir):
    a_file = tmp_path / "a-file"
    a_file.write_text("mine\n")
    grid = ["--script", CONTROL, "--envs", "CartPole-v1", "--methods", "adam", "--seeds", "1"]
    for out, message in (
        (a_file, f"error: --out {a_file} is a file, not a folder"),
        (a_file / "under", f"error: --out {a_file / 'under'}: cannot write there (Not a directory)"),
        (unwritable_dir / "sweep", f"error: --out {unwritable_dir / 'sweep'}: cannot write there ("),
        (unwritable_dir, f"error: --out {unwritable_dir}: cannot write there ("),
    ):
        result = tool("sweep.py", *grid, "--out", out, "--", *SWEEP_FLAGS, expect_rc=2)
        assert result.stderr.count("\n") == 1 and result.stderr.startswith(message), result.stderr
        assert result.stdout == ""
        result = tool("plot.py", hand_made_runs, "--out", out, expect_rc=2)
        assert result.stderr.splitlines()[-1].startswith(message), result.stderr  # after the notes on the runs
        assert result.stdout == "" and "Traceback" not in result.stderr
    assert a_file.read_text() == "mine\n"

    # collect.py: into a file, a read-only folder, or a tree where one run's folder is a file: refused before it copies.
    src = tmp_path / "src"
    for seed in (1, 2, 3, 4):
        write_run(src / "CartPole-v1" / "adam", "seed", ADAM, seed, [10] * 6)
    for dst, message in (
        (a_file, f"error: {a_file} is a file, not a folder"),
        (unwritable_dir / "results", "cannot write in"),
        (unwritable_dir, "cannot write in"),
    ):
        result = tool("collect.py", src, dst, expect_rc=2)
        assert result.stderr.count("\n") == 1 and message in result.stderr and result.stdout == "", result.stderr
    dst = tmp_path / "dst"
    blocker = dst / "CartPole-v1" / "adam" / "seed-adam-3"
    blocker.parent.mkdir(parents=True)
    blocker.write_text("not a folder\n")
    result = tool("collect.py", src, dst, expect_rc=2)
    assert (
        result.stderr
        == f"error: cannot copy into {blocker}: {blocker} is a file, where {blocker} needs a folder; nothing copied\n"
    )
    assert file_bytes(dst) == {str(blocker): b"not a folder\n"}  # none of the other three copied
    blocker.unlink()
    assert "4 completed runs copied" in tool("collect.py", src, dst).stdout

    # wandb_sweep.py --config through a file.
    sweep_grid = ["--script", CONTROL, "--envs", "CartPole-v1", "--methods", "adam"]
    result = tool("wandb_sweep.py", *sweep_grid, "--config", a_file / "sweep.yaml", expect_rc=2)
    assert result.stderr == f"error: --config {a_file / 'sweep.yaml'}: cannot write it (Not a directory)\n"

    # reference_runs.py --compare with a set that is missing.
    result = tool("reference_runs.py", "--compare", tmp_path / "nowhere", tmp_path, expect_rc=2)
    assert result.stderr.startswith(f"error: --compare: {tmp_path / 'nowhere'} lacks control-adam/metrics.jsonl")
    assert result.stdout == "" and result.stderr.count("\n") == 1


def test_decimals_below_zero_are_refused_in_one_line(hand_made_runs):
    for name in ("aggregate.py", "lr_selection.py"):
        refused = tool(name, hand_made_runs, "--decimals", -1, expect_rc=2)
        assert refused.stderr == "error: --decimals must be at least 0, got -1\n" and refused.stdout == ""


def test_runs_whose_protocol_flags_differ_are_neither_compared_nor_pooled(tmp_path):
    # Adam at 6 updates a task against TRAC at 40: the table printed +532% and a p-value for them, without a word.
    runs = tmp_path / "runs"
    for seed in (1, 2, 3):
        write_run(runs, "CartPole-v1", ADAM, seed, [10 + seed] * 12, updates_per_task=6)
        write_run(runs, "CartPole-v1", TRAC, seed, [60 + seed] * 80, updates_per_task=40)
        write_run(runs, "CartPole-v1", CRELU, seed, [20 + seed] * 80, updates_per_task=40)
    result = tool("aggregate.py", runs, "--difference", "--normalized")
    _, rows = markdown_rows(result.stdout, "### trac against the others")
    assert rows["CartPole-v1"][:2] == ["–", "–"] and rows["CartPole-v1"][2] != "–"  # adam: none; crelu: a p-value
    assert (
        "Not compared, since their runs differ in a protocol flag (–): CartPole-v1 trac vs adam: --updates-per-task 40 vs 6"
        in (result.stdout)
    )
    _, rows = markdown_rows(result.stdout, "### trac minus the others")
    assert rows["CartPole-v1"][0] == "–" and rows["CartPole-v1"][1].startswith("+")
    _, rows = markdown_rows(result.stdout, "### Mean normalized reward")
    assert rows["CartPole-v1"][-2:][0] == "–" and result.stdout.count("Not compared") == 3
    # The flags that only watch a run (and the seed) are not protocol: runs that differ in them are compared.
    for run_dir in glob.glob(str(runs / "*adam*")):
        summary = json.loads(open(os.path.join(run_dir, "summary.json")).read())
        summary["args"].update(updates_per_task=40, cuda=True, checkpoint_every=7, exp_name="x", run_dir=run_dir)
        open(os.path.join(run_dir, "summary.json"), "w").write(json.dumps(summary))
    assert "Not compared" not in tool("aggregate.py", runs).stdout

    # TRAC seeds made with another --shift or --max-episode-steps used to be pooled into one cell.
    mixed = tmp_path / "mixed"
    for seed, extra in ((1, {}), (2, {}), (3, {"shift": "gravity"}), (4, {"shift": "gravity", "max_episode_steps": 200})):
        write_run(mixed, "CartPole-v1", {**TRAC, "shift": "observation", "max_episode_steps": 400, **extra}, seed, [seed] * 6)
    write_run(mixed, "CartPole-v1", {**ADAM, "shift": "observation", "max_episode_steps": 400}, 1, [5] * 6)
    result = tool("aggregate.py", mixed, "--methods", "adam,trac")
    header, rows = markdown_rows(result.stdout, "### Cumulative reward")
    assert header == [
        "adam",
        "trac [max_episode_steps=200, shift=gravity]",
        "trac [max_episode_steps=400, shift=gravity]",
        "trac [max_episode_steps=400, shift=observation]",
    ]
    assert rows["CartPole-v1"] == ["30.00 (1)", "24.00 (1)", "18.00 (1)", "9.00 ± 3.00 (2)"]
    assert "note: the CartPole-v1/trac runs differ in --max-episode-steps, --shift: not pooled" in result.stderr
    assert "### trac against the others" not in result.stdout  # no cell is plain trac: nothing is set against adam
    # --best-setting picks a value only over runs of one protocol.
    sweep_dir = tmp_path / "adamw"
    write_run(sweep_dir, "CartPole-v1", {"optimizer": "adam", "weight_decay": 0.1}, 1, [10] * 6)
    write_run(sweep_dir, "CartPole-v1", {"optimizer": "adam", "weight_decay": 1.0}, 1, [20] * 12, updates_per_task=6)
    refused = tool("aggregate.py", sweep_dir, "--best-setting", "adamw", expect_rc=2)
    assert refused.stderr.splitlines()[-1] == (
        "error: --best-setting 'adamw': the CartPole-v1 runs of adamw differ in --updates-per-task 3 vs 6: "
        "no value can be picked over them"
    ), refused.stderr
    assert refused.stdout == ""
    # lr_selection.py scores Adam's lrs against TRAC, reset_split.py sets TRAC against the authors' package: the same rule.
    lrs = tmp_path / "lrs"
    for seed in (1, 2):
        write_run(lrs, "CartPole-v1", ADAM, seed, [10] * 6)
        write_run(lrs, "CartPole-v1", {"optimizer": "adam", "learning_rate": 1e-3}, seed, [20] * 6)
        write_run(lrs, "CartPole-v1", TRAC, seed, [30] * 12, updates_per_task=6)
    refused = tool("lr_selection.py", lrs, expect_rc=2)
    assert refused.stderr.splitlines()[-1] == (
        "error: CartPole-v1: the runs of Adam's lr sweep and TRAC differ in --updates-per-task 3 vs 6: they cannot be compared"
    ), refused.stderr
    split = tmp_path / "split"
    for seed in (1, 2):
        write_run(split, "CartPole-v1", {**TRAC, "max_episode_steps": 400}, seed, [10] * 6, scales=[0.1] * 6)
        write_run(
            split, "CartPole-v1", {"optimizer": "trac-official", "max_episode_steps": 200}, seed, [10] * 6, scales=[0.1] * 6
        )
    refused = tool("reset_split.py", split, expect_rc=2)
    assert refused.stderr.splitlines()[-1] == (
        "error: CartPole-v1: the runs of trac and trac_official differ in --max-episode-steps 400 vs 200: they cannot be "
        "compared"
    ), refused.stderr


MINATAR = "ppo_minatar_lifelong.py"
MINATAR_TINY = "--num-tasks 2 --num-envs 2 --num-steps 32 --num-minibatches 2 --steps-per-task 192 --no-cuda".split()


def test_a_minatar_sweep_runs_on_its_games_axis_and_aggregates_as_a_suite_of_its_own(tmp_path):
    out = tmp_path / "minatar"
    grid = ["--script", MINATAR, "--games", "Breakout+SpaceInvaders", "--seeds", "1", "--out", out]
    # Its task axis is --games, as Atari's; its suite's lr default is 1e-3, so adam_lr at 0.01 is a method of its own.
    plan = tool("sweep.py", *grid, "--methods", "adam,trac,adam_lr", "--learning-rate", 0.01, "--dry-run", "--", *MINATAR_TINY)
    run_dir = out / "Breakout+SpaceInvaders"
    assert plan.stdout.splitlines() == [
        shlex.join(
            [
                sys.executable,
                MINATAR,
                "--games",
                "Breakout,SpaceInvaders",
                *flags,
                "--seed",
                "1",
                "--run-dir",
                str(run_dir / name),
            ]
            + MINATAR_TINY
        )
        + "  # start"
        for flags, name in (
            (["--optimizer", "adam"], "adam/seed1"),
            (["--optimizer", "trac"], "trac/seed1"),
            (["--optimizer", "adam", "--learning-rate", "0.01"], "adam_lr-0.01/seed1"),
        )
    ]
    refused = tool("sweep.py", *grid, "--methods", "adam,adam_lr", "--learning-rate", 1e-3, "--dry-run", expect_rc=2)
    assert refused.stderr == "error: two methods of the grid have the same flags; drop one\n"  # adam_lr-0.001 is adam

    # Real runs: their run dirs are the ones planned, and the same sweep again skips them.
    tool("sweep.py", *grid, "--methods", "adam,trac", "--workers", 2, "--", *MINATAR_TINY)
    summary = read_summary(run_dir / "trac" / "seed1")
    assert (
        summary["script"] == MINATAR and summary["completed"] is True and summary["args"]["games"] == "Breakout,SpaceInvaders"
    )
    again = tool("sweep.py", *grid, "--methods", "adam,trac", "--dry-run", "--", *MINATAR_TINY).stdout.splitlines()
    assert again == [
        "# skip Breakout+SpaceInvaders/adam/seed1: completed",
        "# skip Breakout+SpaceInvaders/trac/seed1: completed",
    ]

    # aggregate.py: the runs are an env of the minatar suite, after control's; a run at lr 0.01 is adam_lr-0.01, not adam.
    shutil.copytree(run_dir / "adam" / "seed1", tmp_path / "lr" / "seed1")
    at_lr = read_summary(tmp_path / "lr" / "seed1")
    at_lr["args"]["learning_rate"] = 0.01
    (tmp_path / "lr" / "seed1" / "summary.json").write_text(json.dumps(at_lr))
    for method_args in (ADAM, TRAC):
        write_run(tmp_path / "control", "CartPole-v1", method_args, 1, [10] * 6)
    result = tool("aggregate.py", tmp_path / "control", out, tmp_path / "lr", "--scale", 1, "--decimals", 2)
    header, rows = markdown_rows(result.stdout, "### Cumulative reward")
    assert header == ["adam", "trac", "adam_lr-0.01"] and list(rows) == ["CartPole-v1", "Breakout+SpaceInvaders"]
    adam_sum, trac_sum = read_summary(run_dir / "adam" / "seed1")["cumulative_reward"], summary["cumulative_reward"]
    # (the run at lr 0.01 is a copy of adam's, its sum too)
    assert rows["Breakout+SpaceInvaders"] == [f"{adam_sum:.2f} (1)", f"{trac_sum:.2f} (1)", f"{adam_sum:.2f} (1)"]
    _, rows = markdown_rows(result.stdout, "### trac against the others")
    assert list(rows) == [
        "CartPole-v1",
        "Breakout+SpaceInvaders",
        "**control** (mean over 1 env)",
        "**minatar** (mean over 1 env)",
    ]


def test_metric_reads_any_numeric_field_of_the_rows_and_names_those_there_are_when_absent(tmp_path, monkeypatch):
    # The diagnostics of issue 58 (dormant_fraction_policy, grad_norm, ...) are read as scale is: per update, nulls left out.
    runs = tmp_path / "runs"
    for seed in (1, 2):
        dormant = [0.1 * seed] * 3 + [0.3 * seed] * 3  # a run's mean: 0.2 at seed 1, 0.4 at seed 2
        fields = {"dormant_fraction_policy": dormant, "grad_norm": [1.0, None, 3.0, 3.0, 3.0, 3.0], "game": ["Breakout"] * 6}
        write_run(runs, "CartPole-v1", ADAM, seed, [10] * 6, fields=fields)
        write_run(runs, "CartPole-v1", TRAC, seed, [20] * 6, fields={"grad_norm": [0.5 + seed] * 6})  # 1.5, 2.5
    result = tool("aggregate.py", runs, "--metric", "dormant_fraction_policy", "--metric", "grad_norm")
    header, rows = markdown_rows(result.stdout, "### dormant_fraction_policy: mean over a run's updates")
    # adam: the seeds' means 0.2 and 0.4, standard error 0.1; trac's runs do not log it.
    assert header == ["adam", "trac"] and rows["CartPole-v1"] == ["0.3 ± 0.1 (2)", "–"]
    _, rows = markdown_rows(result.stdout, "### grad_norm: mean over a run's updates")
    assert rows["CartPole-v1"] == ["2.6 ± 0 (2)", "2 ± 0.5 (2)"]  # (1 + 3 * 4) / 5: the null is left out
    # --updates: over updates 2-4 only, adam's dormant fraction is (0.1 + 0.1 + 0.3) / 3 x seed; grad_norm's null is out.
    result = tool("aggregate.py", runs, "--metric", "dormant_fraction_policy", "--metric", "grad_norm", "--updates", "2-4")
    _, rows = markdown_rows(result.stdout, "### dormant_fraction_policy: mean over a run's updates 2-4")
    assert rows["CartPole-v1"] == ["0.25 ± 0.083 (2)", "–"]  # seeds 1 and 2: 0.5/3 and 1/3
    _, rows = markdown_rows(result.stdout, "### grad_norm: mean over a run's updates 2-4")
    assert rows["CartPole-v1"] == ["3 ± 0 (2)", "2 ± 0.5 (2)"]
    # --difference: trac minus adam of the runs' means, paired by seed as the cumulative reward is: -1.1 and -0.1, mean
    # -0.6, standard error 0.5, t(0.975, 1) = 12.706; the field no trac run logs is not compared.
    both = ("--metric", "grad_norm", "--metric", "dormant_fraction_policy")
    result = tool("aggregate.py", runs, *both, "--difference", "--holm")
    header, rows = markdown_rows(result.stdout, "### trac minus the others: difference of the runs' mean grad_norm [95%")
    assert header == ["trac - adam"] and rows["CartPole-v1"] == ["-0.60 [-6.95, +5.75] (paired, 2 seeds)"]
    _, rows = markdown_rows(result.stdout, "### trac minus the others: difference of the runs' mean dormant_fraction_policy")
    assert rows["CartPole-v1"] == ["–"]
    result = tool("aggregate.py", runs, "--metric", "grad_norm", "--updates", "1-1", "--difference")
    _, rows = markdown_rows(result.stdout, "### trac minus the others: difference of the runs' mean grad_norm over updates 1")
    assert rows["CartPole-v1"] == ["+1.00 [-5.35, +7.35] (paired, 2 seeds)"]  # 1.5 - 1 and 2.5 - 1
    for spec, message in (("4-2", "1 <= FIRST <= LAST"), ("0-3", "1 <= FIRST <= LAST"), ("x", "FIRST-LAST")):
        assert message in tool("aggregate.py", runs, "--metric", "grad_norm", "--updates", spec, expect_rc=2).stderr
    assert "add --metric" in tool("aggregate.py", runs, "--updates", "1-2", expect_rc=2).stderr
    # A field that no row holds as a number (absent, or text like MinAtar's game) is refused, naming those there are.
    there = "dormant_fraction_policy, episode_return, episodes, global_step, grad_norm, sps, task, update"
    for metric in ("feature_rank", "game"):
        for name, more in (("aggregate.py", []), ("plot.py", ["--out", tmp_path / "plots"])):
            refused = tool(name, runs, "--metric", metric, *more, expect_rc=2)
            assert refused.stderr == (
                f"error: --metric {metric!r}: no metrics row of these runs holds it as a number; they hold {there}\n"
            ), refused.stderr
            assert refused.stdout == ""
    assert not (tmp_path / "plots").exists()

    # plot.py: one figure per --metric, each method's mean ± SE over seeds per update.
    result = tool("plot.py", runs, "--out", tmp_path / "plots", "--metric", "dormant_fraction_policy", "--metric", "grad_norm")
    for metric in ("dormant_fraction_policy", "grad_norm"):
        path = tmp_path / "plots" / f"metric-{metric}.png"
        assert path.read_bytes()[:4] == b"\x89PNG" and f"wrote {path}" in result.stdout
    figures = []
    monkeypatch.setattr(plot.plt, "close", figures.append)  # keep the figure to look at
    loaded = aggregate.load_runs([str(runs)])
    plot.plot_metric(aggregate.group_runs(loaded), ["CartPole-v1"], ["adam", "trac"], "grad_norm", str(tmp_path / "g.png"))
    (figure,) = figures
    lines = {line.get_label(): line.get_ydata() for line in figure.axes[0].get_lines() if line.get_label() in ("adam", "trac")}
    assert np.array_equal(lines["adam"], [1.0, np.nan, 3.0, 3.0, 3.0, 3.0], equal_nan=True)
    assert lines["trac"].tolist() == [2.0] * 6
    refused = tool("plot.py", runs, "--metric", "grad_norm", "--bars", "cumulative", expect_rc=2)
    assert refused.stderr == "error: --metric draws a field per update; it cannot go with --bars\n"
    # A run that does not log the field (made before the diagnostics) adds nothing to its line, nor to the legend's n.
    write_run(runs, "CartPole-v1", ADAM, 3, [10] * 6)
    figures.clear()
    loaded = aggregate.load_runs([str(runs)])
    plot.plot_metric(aggregate.group_runs(loaded), ["CartPole-v1"], ["adam"], "dormant_fraction_policy", str(tmp_path / "d"))
    (figure,) = figures
    assert [text.get_text() for text in figure.legends[0].get_texts()] == ["adam (n=2)"]  # seeds 1 and 2; 3 runs in all
    (line,) = [line for line in figure.axes[0].get_lines() if line.get_label() == "adam"]
    assert line.get_ydata().tolist() == pytest.approx([0.15] * 3 + [0.45] * 3)  # seeds 1 and 2's mean
