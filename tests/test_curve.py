"""experiments/curve.py: learning curves as a table, on hand-made run dirs."""

import os
import subprocess
import sys

from test_experiments import write_run

import curve  # experiments/ is on sys.path through test_experiments
from run_files import REPO


def test_windows_average_the_episodes_that_ended_in_them_weighted_by_count():
    rows = [
        {"global_step": 10, "episode_return": 1.0, "episodes": 1},
        {"global_step": 20, "episode_return": 4.0, "episodes": 3},  # window 1 (steps 1-20): (1 + 12) / 4
        {"global_step": 30, "episode_return": None, "episodes": 0},  # window 2 holds no episode
        {"global_step": 40, "episode_return": None, "episodes": 0},
        {"global_step": 50, "episode_return": 7.0, "episodes": 2},
    ]
    assert curve.window_means(rows, 20) == {0: 13 / 4, 2: 7.0}


def test_the_table_has_a_column_per_run_a_dash_for_no_episode_and_blanks_past_a_runs_end(tmp_path):
    write_run(tmp_path, "CartPole-v1", {"optimizer": "adam", "learning_rate": 0.01}, 1, [1, 3, None, None, 5, 7])
    write_run(tmp_path, "CartPole-v1", {"optimizer": "trac", "learning_rate": 0.01}, 1, [2, 2, 8], updates_per_task=3)
    result = subprocess.run(
        [sys.executable, os.path.join(REPO, "experiments", "curve.py"), str(tmp_path), "--every", "20", "--decimals", "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [
        "| steps | CartPole-v1 adam 1 | CartPole-v1 trac 1 |",
        "|---|---|---|",
        "| 20 | 2.0 | 2.0 |",
        "| 40 | - | 8.0 |",
        "| 60 | 6.0 |  |",
    ]


def test_bad_input_is_one_line_and_exit_code_2(tmp_path):
    for flags in (["--every", "0"], ["--decimals", "-1"], []):
        result = subprocess.run(
            [sys.executable, os.path.join(REPO, "experiments", "curve.py"), str(tmp_path), *flags],
            capture_output=True,
            text=True,
            timeout=120,
        )
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), (flags, result.stderr)
