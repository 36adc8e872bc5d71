"""experiments/revisit.py: a game's second visit against its first, paired by seed, on hand-made run dirs."""

import subprocess
import sys

from scipy import stats
from test_experiments import write_run

import revisit  # experiments/ is on sys.path through test_experiments
from run_files import REPO

ADAM = {"optimizer": "adam"}
GAMES = ["A", "A", "B", "B", "A", "A", "B", "B"]  # 4 tasks of 2 updates: A, B, A, B
RETURNS = {  # per seed; a None update has no finished episode and does not count in its task's mean
    1: [4, 6, 10, 10, 2, 2, 10, 10],  # A 5 then 2, B 10 then 10
    2: [3, 3, 8, 8, 1, 1, 9, 9],  # A 3 then 1, B 8 then 9
    3: [6, None, 5, 5, 2, 4, 6, None],  # A 6 then 3, B 5 then 6
}


def make_runs(root):
    for seed, returns in RETURNS.items():
        write_run(root, "minatar5", ADAM, seed, returns, updates_per_task=2, fields={"game": GAMES})


def test_a_games_second_visit_is_compared_with_its_first_by_seed(tmp_path):
    make_runs(tmp_path / "runs")
    result = subprocess.run(
        [sys.executable, str(REPO / "experiments" / "revisit.py"), str(tmp_path / "runs"), "--decimals", "2"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    p_a, p_b = (stats.ttest_1samp(d, 0.0).pvalue for d in ([-3, -2, -3], [0, 1, 1]))
    a_low, a_high = stats.ttest_1samp([-3, -2, -3], 0.0).confidence_interval()
    assert p_a < p_b  # so Holm doubles A's p and gives B the larger of its own and that
    assert (
        lines[2]
        == f"| adam | A | 3 | 4.67 | 2.00 | -2.67 [{a_low:+.2f}, {a_high:+.2f}] | 3 of 3 | {p_a:.3g} | {2 * p_a:.3g} |"
    )
    assert lines[3].startswith("| adam | B | 3 | 7.67 | 8.33 | +0.67 [") and "| 0 of 3 |" in lines[3]
    assert lines[3].endswith(f"| {p_b:.3g} | {max(p_b, 2 * p_a):.3g} |")
    assert len(lines) == 4


def test_holm_is_the_step_down_adjustment():
    assert revisit.holm([0.01, 0.04, 0.03]) == [0.03, 0.06, 0.06]  # 3 x 0.01, 2 x 0.03, max(1 x 0.04, 0.06)
    assert revisit.holm([0.5, 0.9]) == [1.0, 1.0]


def test_runs_that_name_no_game_are_refused_in_one_line(tmp_path):
    write_run(tmp_path / "runs", "CartPole-v1", ADAM, 1, [1] * 6)
    result = subprocess.run(
        [sys.executable, str(REPO / "experiments" / "revisit.py"), str(tmp_path / "runs")], capture_output=True, text=True
    )
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        f"error: no completed run under {tmp_path / 'runs'} plays a game twice"
    ]
