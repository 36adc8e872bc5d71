"""experiments/lr_selection.py's four tables, checked by hand on tiny hand-made run dirs."""

import dataclasses
import json
import os
import sys

import pytest
from test_experiments import EXPERIMENTS, markdown_rows, paired_by_formula, tool, write_run

sys.path.insert(0, EXPERIMENTS)
import lr_selection

ENVS = ("Acrobot-v1", "CartPole-v1", "LunarLander-v3")  # the tables' order
# Each run: 6 updates (2 tasks of 3) at one episode return, so its cumulative reward is 6 times it.
# {env: {lr: per-update return at seeds 1, 2, 3}}; lr 0.01 is the script's default, the method `adam`.
ADAM_RETURNS = {
    "CartPole-v1": {0.01: [10, 20, 30], 1e-3: [40, 10, 40], 1e-4: [20, 35, 20]},  # means 20, 30, 25
    "Acrobot-v1": {0.01: [-50, -50, -50], 1e-3: [-40, -60, -20], 1e-4: [-30, -30, -30]},  # -50, -40, -30
    "LunarLander-v3": {0.01: [-10, -10, -10], 1e-3: [-20, -5, -20], 1e-4: [-30, -30, -30]},  # -10, -15, -30
}
# TRAC at seeds 1-4; seed 4 has no Adam run, so no comparison may use it.
TRAC_RETURNS = {"CartPole-v1": [30, 30, 30, 100], "Acrobot-v1": [-45, -35, -40, 0], "LunarLander-v3": [-12, -8, -16, 50]}
# summary.json's wall_time_s: every Adam run of the env, and TRAC's runs at seeds 1-4.
ADAM_WALL = {"CartPole-v1": 720, "Acrobot-v1": 360, "LunarLander-v3": 3600}
TRAC_WALL = {"CartPole-v1": [360, 360, 360, 1800], "Acrobot-v1": [180] * 4, "LunarLander-v3": [3600] * 4}


def cum(env, lr, seed):
    return 6 * ADAM_RETURNS[env][lr][seed - 1]


def trac_cum(env, seed):
    return 6 * TRAC_RETURNS[env][seed - 1]


def with_wall_time(run_dir, seconds):
    path = os.path.join(run_dir, "summary.json")
    with open(path) as f:
        summary = json.load(f)
    with open(path, "w") as f:
        json.dump({**summary, "wall_time_s": seconds}, f)


@pytest.fixture(scope="module")
def sweep_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("lr") / "runs"
    for env, by_lr in ADAM_RETURNS.items():
        for lr, returns in by_lr.items():
            method = {"optimizer": "adam"} if lr == 0.01 else {"optimizer": "adam", "learning_rate": lr}
            for seed, value in enumerate(returns, start=1):
                with_wall_time(write_run(root, env, method, seed, [value] * 6), ADAM_WALL[env])
        for seed, (value, wall) in enumerate(zip(TRAC_RETURNS[env], TRAC_WALL[env]), start=1):
            with_wall_time(write_run(root, env, {"optimizer": "trac"}, seed, [value] * 6), wall)
    # Not of the sweep: AdamW, far ahead of everything.
    write_run(root, "CartPole-v1", {"optimizer": "adam", "weight_decay": 0.1}, 1, [1000] * 6)
    return root


@pytest.fixture(scope="module")
def data(sweep_runs):
    return lr_selection.sweep_of(lr_selection.load_runs([str(sweep_runs)]))


def test_the_sweep_is_adam_and_adam_lr_and_trac_only(data):
    assert sorted(data) == sorted(ENVS)
    assert sorted(data["CartPole-v1"]["adam"]) == [1e-4, 1e-3, 0.01]
    assert sorted(data["CartPole-v1"]["trac"]) == [1, 2, 3, 4]
    assert lr_selection.ranks({0.1: {1: 5}, 0.2: {1: 7}, 0.3: {1: 5}}, [1]) == {0.2: 1, 0.1: 2, 0.3: 2}


def test_cost_table_by_hand(data):
    _, rows = markdown_rows(lr_selection.cost_table(data, list(ENVS)), "### Cost")
    # CartPole: 9 Adam runs of 720 s = 1.8 h; TRAC's mean (360 * 3 + 1800) / 4 = 720 s = 0.2 h; 9x, per seed 3x.
    assert rows["CartPole-v1"] == ["3", "3", "9", "1.80", "0.200 (4)", "9", "3.0"]
    # Acrobot: 9 x 360 s = 0.9 h against 180 s = 0.05 h: 18x, per seed 6x.
    assert rows["Acrobot-v1"] == ["3", "3", "9", "0.90", "0.050 (4)", "18", "6.0"]
    assert rows["LunarLander-v3"] == ["3", "3", "9", "9.00", "1.000 (4)", "9", "3.0"]
    # All: 27 runs, 11.7 h, against one TRAC run an env, 0.2 + 0.05 + 1 = 1.25 h: 9.36x.
    assert rows["all envs"] == ["", "", "27", "11.70", "1.250 (one an env)", "9", ""]


def difference_cells(adam, trac, decimals=2):
    mean, low, high, p = paired_by_formula(adam, trac)
    return f"{mean:+.{decimals}f} [{low:+.{decimals}f}, {high:+.{decimals}f}]", f"{p:.3g}"


def test_leave_one_env_out_by_hand(data):
    _, rows = markdown_rows(lr_selection.leave_one_env_out_table(data, list(ENVS), 1.0, 2), "### Leave one env out")
    # Ranks of the lrs' means (1 the best): CartPole 1e-3 1, 1e-4 2, 0.01 3; Acrobot 1e-4 1, 1e-3 2, 0.01 3;
    # LunarLander 0.01 1, 1e-3 2, 1e-4 3.
    # CartPole's target: mean ranks over Acrobot and LunarLander are 2, 2, 2: a tie, so the smallest lr, 1e-4
    # (CartPole's own best is 1e-3; 1e-4 is second there).
    seeds = [1, 2, 3]
    adam = [cum("CartPole-v1", 1e-4, s) for s in seeds]  # 120, 210, 120
    trac = [trac_cum("CartPole-v1", s) for s in seeds]  # 180 each; seed 4 left out
    assert rows["CartPole-v1"][:4] == ["0.0001 (1, 3; 2)", "0.001 (rank 2 of 3)", "150.00 ± 30.00 (3)", "180.00 ± 0.00 (3)"]
    assert rows["CartPole-v1"][4:] == list(difference_cells(adam, trac))
    assert rows["CartPole-v1"][4].startswith("-30.00 [")
    # Acrobot's target: CartPole and LunarLander give 1e-3 ranks 1 and 2 (mean 1.5), 0.01 3 and 1 (2), 1e-4 2 and 3.
    adam = [cum("Acrobot-v1", 1e-3, s) for s in seeds]  # -240, -360, -120
    trac = [trac_cum("Acrobot-v1", s) for s in seeds]  # -270, -210, -240
    assert rows["Acrobot-v1"][:3] == ["0.001 (1, 2; 1.5)", "0.0001 (rank 2 of 3)", "-240.00 ± 69.28 (3)"]
    assert rows["Acrobot-v1"][4:] == list(difference_cells(adam, trac))
    assert rows["Acrobot-v1"][4].startswith("+0.00 [")
    # LunarLander's target: Acrobot and CartPole give 1e-4 ranks 1 and 2, 1e-3 2 and 1 (both 1.5): the smaller, 1e-4.
    assert rows["LunarLander-v3"][:3] == ["0.0001 (1, 2; 1.5)", "0.01 (rank 3 of 3)", "-180.00 ± 0.00 (3)"]
    assert rows["LunarLander-v3"][4].startswith("-108.00 [")  # -180 against -72, -48, -96


def test_a_pick_rerun_at_more_seeds_is_scored_on_the_sweeps_seeds(data):
    by_seed = data["CartPole-v1"]["adam"][1e-4]
    extra = {
        **data["CartPole-v1"],
        "adam": {
            **data["CartPole-v1"]["adam"],
            1e-4: {**by_seed, 4: dataclasses.replace(by_seed[1], seed=4, rows=[{"update": 1, "episode_return": 1000.0}])},
        },
    }
    _, rows = markdown_rows(
        lr_selection.leave_one_env_out_table({**data, "CartPole-v1": extra}, list(ENVS), 1.0, 2), "### Leave one env out"
    )
    assert rows["CartPole-v1"][2:4] == ["150.00 ± 30.00 (3)", "180.00 ± 0.00 (3)"]  # seed 4 (1000) left out


def test_seed_splits_by_hand(data):
    _, rows = markdown_rows(lr_selection.seed_split_table(data, list(ENVS), 1.0, 2), "### Seed splits")
    # CartPole: picked on seeds {1, 2} -> 1e-4 (means 15, 25, 27.5 a step), scored on seed 3: 120, TRAC 180, -60;
    # {1, 3} -> 1e-3 (20, 40, 20), on seed 2: 60, -120; {2, 3} -> 1e-4 (25, 25, 27.5), on seed 1: 120, -60.
    # In-sample: 1e-3 on seeds 1-3, 240, 60, 240 against 180 each: +0.
    assert rows["CartPole-v1"] == [
        "3",
        "0.001: 1, 0.0001: 2",
        "100.00 [60.00, 120.00]",
        "-80.00 [-120.00, -60.00]",
        "0 of 3",
        "0.001: +0.00",
    ]
    # Acrobot: every split picks 1e-4 ({1, 3} ties 1e-3 and 1e-4 at -30 a step: the smaller), -180 on every seed,
    # against TRAC's -240 (seed 3), -210 (seed 2), -270 (seed 1).
    assert rows["Acrobot-v1"] == [
        "3",
        "0.0001: 3",
        "-180.00 [-180.00, -180.00]",
        "+60.00 [+30.00, +90.00]",
        "3 of 3",
        "0.0001: +60.00",
    ]
    # LunarLander: 0.01 every time, -60 against -96, -48, -72.
    assert rows["LunarLander-v3"] == [
        "3",
        "0.01: 3",
        "-60.00 [-60.00, -60.00]",
        "+12.00 [-12.00, +36.00]",
        "2 of 3",
        "0.01: +12.00",
    ]


def test_random_lr_by_hand(data):
    _, rows = markdown_rows(lr_selection.random_lr_table(data, list(ENVS), 1.0, 2), "### An lr drawn uniformly")
    # CartPole: per seed the mean over the 3 lrs, times 6: (10+40+20)*2 = 140, (20+10+35)*2 = 130, (30+40+20)*2 = 180.
    per_seed = [140, 130, 180]
    assert rows["CartPole-v1"][:3] == ["3", "150.00 ± 15.28 (3)", "180.00 ± 0.00 (3)"]
    assert rows["CartPole-v1"][3:] == list(difference_cells(per_seed, [180] * 3))
    assert rows["CartPole-v1"][3].startswith("-30.00 [")
    # Acrobot: -240, -280, -200 against -270, -210, -240; LunarLander: -120, -90, -120 against -72, -48, -96.
    assert rows["Acrobot-v1"][3:] == list(difference_cells([-240, -280, -200], [-270, -210, -240]))
    assert rows["Acrobot-v1"][1] == "-240.00 ± 23.09 (3)"
    assert rows["LunarLander-v3"][3:] == list(difference_cells([-120, -90, -120], [-72, -48, -96]))
    assert rows["LunarLander-v3"][3].startswith("-38.00 [")


def test_command_line_scale_and_decimals(sweep_runs):
    out = tool("lr_selection.py", sweep_runs, "--scale", "6", "--decimals", "1").stdout
    _, rows = markdown_rows(out, "### An lr drawn uniformly")
    assert rows["CartPole-v1"][1] == "25.0 ± 2.5 (3)"  # 150 / 6, 15.28 / 6
    _, rows = markdown_rows(out, "### Cost")
    assert rows["CartPole-v1"][3] == "1.80"  # hours do not scale
    assert "Numbers: cumulative reward / 6." in out
    tool("lr_selection.py", sweep_runs, "--scale", "0", expect_rc=2)
