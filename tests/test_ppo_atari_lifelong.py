"""Tests of ppo_atari_lifelong.py: tiny CPU runs of the real script as a subprocess."""

import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from run_files import ENV, REPO, TINY, cumulative_reward, read_metrics, read_summary, run, start, task_mean_returns, untimed

SCRIPT = "ppo_atari_lifelong.py"
BATCH = 64  # TINY[SCRIPT]: 2 envs x 32 steps
UPDATES = 6  # 2 tasks x 192 // 64


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """One tiny run per optimizer, shared by the tests that only read its outputs."""
    runs = {}
    for optimizer in ("adam", "trac"):
        run_dir = str(tmp_path_factory.mktemp(f"tiny_{optimizer}"))
        run(SCRIPT, *TINY[SCRIPT], "--optimizer", optimizer, "--run-dir", run_dir)
        runs[optimizer] = run_dir
    return runs


@pytest.mark.parametrize("optimizer", ["adam", "trac"])
def test_tasks_switch_games_and_summary_matches_metrics(tiny_runs, optimizer):
    rows = read_metrics(tiny_runs[optimizer])
    summary = read_summary(tiny_runs[optimizer])

    assert [r["update"] for r in rows] == list(range(1, UPDATES + 1))
    assert [r["global_step"] for r in rows] == [BATCH * u for u in range(1, UPDATES + 1)]
    assert [r["task"] for r in rows] == [0, 0, 0, 1, 1, 1]
    assert [r["game"] for r in rows] == ["UpNDown"] * 3 + ["Galaxian"] * 3
    for row in rows:
        for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "learning_rate"):
            assert math.isfinite(row[key]), (key, row)
        assert 0 < row["entropy"] <= math.log(6) + 1e-6  # a 6-way categorical
        assert (row["episode_return"] is None) == (row["episodes"] == 0)
        if optimizer == "adam":
            assert row["scale"] is None
        else:
            assert isinstance(row["scale"], float) and math.isfinite(row["scale"])

    # Returns are raw game scores, in multiples of 10 points in both games; clipped rewards would
    # sum to small integers (one per scoring event) instead.
    score_sums = [r["episode_return"] * r["episodes"] for r in rows if r["episodes"]]
    assert all(abs(s / 10 - round(s / 10)) < 1e-9 for s in score_sums), score_sums
    assert any(s > 0 for s in score_sums)

    assert summary["script"] == "ppo_atari_lifelong.py"
    assert summary["env_id"] == ["UpNDown", "Galaxian"]
    # PPO learned from the raw scores (the default), not their sign.
    assert all(r["learned_reward_mean"] == pytest.approx(r["raw_reward_mean"]) for r in rows)
    learned_sums = [r["learned_reward_mean"] * BATCH for r in rows]  # sign-clipped ones would be counts of scores
    assert all(abs(x / 10 - round(x / 10)) < 1e-6 for x in learned_sums) and max(learned_sums) >= 10
    assert summary["args"]["gamma"] == 0.999 and summary["args"]["reward_processing"] == "raw"
    assert summary["optimizer"] == optimizer
    assert summary["num_tasks"] == 2 and summary["steps_per_task"] == 192
    assert summary["updates"] == UPDATES
    assert summary["total_timesteps"] == rows[-1]["global_step"]
    assert summary["completed"] is True
    assert summary["cumulative_reward"] == pytest.approx(cumulative_reward(rows))
    assert summary["cumulative_reward"] > 0
    assert summary["task_mean_return"] == pytest.approx(task_mean_returns(rows, 2))
    assert summary["final_scale"] == rows[-1]["scale"]
    assert summary["args"]["games"] == "UpNDown,Galaxian"
    assert summary["args"]["optimizer"] == optimizer


def test_same_seed_gives_same_metrics(tiny_runs, tmp_path):
    run(SCRIPT, *TINY[SCRIPT], "--optimizer", "adam", "--run-dir", str(tmp_path / "again"))
    first, second = untimed(read_metrics(tiny_runs["adam"])), untimed(read_metrics(str(tmp_path / "again")))
    assert first == second
    # Not vacuous: the other seed differs.
    run(SCRIPT, *TINY[SCRIPT], "--optimizer", "adam", "--seed", "2", "--run-dir", str(tmp_path / "seed2"))
    assert untimed(read_metrics(str(tmp_path / "seed2"))) != first


@pytest.mark.parametrize(
    "flags, must_mention",
    [
        (["--games", "UpNDown,MsPacman"], ["UpNDown=6", "MsPacman=9"]),
        (["--games", "UpNDown,NotAGame"], ["NotAGame"]),
        (["--num-minibatches", "3"], ["--num-minibatches"]),
        (["--steps-per-task", "50"], ["--steps-per-task"]),
        (["--max-episode-frames", str(10**14)], ["--max-episode-frames must be at most 2147483647"]),
    ],
)
def test_bad_input_fails_fast_with_one_line(tmp_path, flags, must_mention):
    run_dir = tmp_path / "run"
    base = [f for f in TINY[SCRIPT]]
    for flag, value in zip(flags[::2], flags[1::2]):
        base[base.index(flag) + 1] = value
    result = run(SCRIPT, *base, "--run-dir", str(run_dir), timeout=60, expect_rc=2)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for text in must_mention:
        assert text in lines[0]
    assert not run_dir.exists()  # failed before anything was set up


def test_resume_without_checkpoint_fails_fast(tmp_path):
    result = run(SCRIPT, "--resume", str(tmp_path), timeout=60, expect_rc=2)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "no checkpoint.pt" in lines[0], result.stderr


# The handlers are the shared bookkeeping block's: the control tests cover SIGTERM and W&B, this one
# that the game schedule comes through an interruption.
def test_sigint_then_resume_completes_without_gaps(tmp_path):
    stop_signal, run_dir = signal.SIGINT, str(tmp_path / "run")
    flags = [
        *TINY[SCRIPT],
        "--optimizer",
        "trac",
        "--checkpoint-every",
        "0",
        "--reward-processing",
        "normalize",
        "--run-dir",
        run_dir,
    ]
    # 3 tasks of 3 updates: the third task cycles back to the first game.
    flags[flags.index("--steps-per-task") + 1] = "192"
    flags[flags.index("--num-tasks") + 1] = "3"
    total_updates = 9
    process = start(SCRIPT, *flags)
    metrics_path = os.path.join(run_dir, "metrics.jsonl")
    deadline = time.time() + 240
    while time.time() < deadline and process.poll() is None:
        if os.path.exists(metrics_path) and os.path.getsize(metrics_path) > 0:
            break
        time.sleep(0.05)
    process.send_signal(stop_signal)
    _, stderr = process.communicate(timeout=240)
    assert process.returncode == 128 + stop_signal, stderr
    assert f"notice: {signal.Signals(stop_signal).name}: stopping after this update" in stderr
    assert "interrupted after update" in stderr

    summary = read_summary(run_dir)
    rows = read_metrics(run_dir)
    assert summary["completed"] is False
    assert 1 <= summary["updates"] < total_updates
    assert [r["update"] for r in rows] == list(range(1, summary["updates"] + 1))
    assert os.path.exists(os.path.join(run_dir, "checkpoint.pt"))

    # --checkpoint-every may change on resume: a checkpoint after every update, the last one's read below.
    run(SCRIPT, "--resume", run_dir, "--no-cuda", "--checkpoint-every", "1")
    rows = read_metrics(run_dir)
    summary = read_summary(run_dir)
    assert [r["update"] for r in rows] == list(range(1, total_updates + 1))
    assert [r["game"] for r in rows] == ["UpNDown"] * 3 + ["Galaxian"] * 3 + ["UpNDown"] * 3
    assert [r["task"] for r in rows] == [0] * 3 + [1] * 3 + [2] * 3
    assert all(isinstance(r["scale"], float) for r in rows)
    assert summary["completed"] is True and summary["updates"] == total_updates
    assert summary["num_tasks"] == 3
    assert summary["total_timesteps"] == total_updates * BATCH
    assert summary["cumulative_reward"] == pytest.approx(cumulative_reward(rows))
    assert summary["task_mean_return"] == pytest.approx(task_mean_returns(rows, 3))
    # --reward-processing normalize: the statistics start afresh at each game (the last one has seen
    # its 3 updates x 32 steps x 2 envs only), and PPO learned from the clipped, normalized rewards.
    normalizer = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)["reward_normalizer"]
    assert normalizer["count"] == pytest.approx(1e-4 + 3 * 32 * 2)
    assert all(abs(r["learned_reward_mean"]) <= 10 for r in rows)
    assert any(r["learned_reward_mean"] != pytest.approx(r["raw_reward_mean"]) for r in rows if r["raw_reward_mean"])


def test_rebuilding_envs_does_not_leak_threads_or_memory():
    sys.path.insert(0, str(REPO))
    spec = importlib.util.spec_from_file_location("ppo_atari_lifelong", SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    args = script.Args(num_envs=2, env_threads=2)
    seed_rng = np.random.default_rng(0)

    def thread_names():
        names = []
        for task in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{task}/comm") as f:
                names.append(f.read().strip())
        return sorted(names)

    def thread_count():
        return len(os.listdir("/proc/self/task"))

    def threads_after_close():
        # close() signals the workers; the kernel may list one for a moment while it exits.
        deadline = time.monotonic() + 5.0
        while thread_count() > threads_before and time.monotonic() < deadline:
            time.sleep(0.05)
        return thread_count()

    def rss_mib():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    def build_and_close(times):
        for game in ["qbert", "space_invaders"] * (times // 2):
            envs, _ = script.make_envs(game, args, seed_rng)
            envs.step(np.zeros(args.num_envs, dtype=np.int64))
            assert thread_count() >= threads_before + 2  # the env's workers are running
            envs.close()
            del envs

    threads_before, names_before = thread_count(), thread_names()
    build_and_close(4)
    rss_warm = rss_mib()
    build_and_close(16)
    assert threads_after_close() == threads_before, (names_before, thread_names())
    # A 2-emulator vector env holds about 2.5 MiB: 16 leaked ones would add 40.
    assert rss_mib() - rss_warm < 12


def load_script():
    spec = importlib.util.spec_from_file_location("ppo_atari_lifelong", SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_the_official_pipeline_by_default(tmp_path):
    """One 210x160 RGB frame per observation, sticky actions, no noop or fire reset, raw rewards,
    gamma 0.999, and a network whose first fully connected layer fits that frame."""
    script = load_script()
    args = script.Args(num_envs=2)
    assert script.OBS_SHAPES[args.preprocessing] == (1, 210, 160, 3)
    settings = script.PREPROCESSING[args.preprocessing]
    assert (
        settings["repeat_action_probability"],
        settings["noop_max"],
        settings["use_fire_reset"],
        settings["maxpool"],
        settings["frameskip"],
    ) == (0.25, 0, False, False, 4)
    assert (args.gamma, args.reward_processing) == (0.999, "raw")
    envs, obs = script.make_envs("qbert", args, np.random.default_rng(0))
    assert obs.shape == (2, 1, 210, 160, 3) and obs.dtype == np.uint8
    agent = script.Agent(script.OBS_SHAPES[args.preprocessing], 6)
    assert agent.network[5].in_features == 32 * 27 * 20  # 210 x 160 after three halvings
    _, _, _, value = agent.get_action_and_value(torch.as_tensor(obs))
    assert value.shape == (2,)
    envs.close()
    dm = script.Args(preprocessing="deepmind")
    assert script.OBS_SHAPES[dm.preprocessing] == (4, 84, 84)
    assert script.Agent(script.OBS_SHAPES[dm.preprocessing], 6).network[5].in_features == 32 * 11 * 11
    # A tiny run of the default pipeline, with the sign of the rewards for learning.
    flags = [f for f in TINY[SCRIPT] if f not in ("--preprocessing", "deepmind")]
    flags[flags.index("--num-steps") + 1] = "16"
    flags[flags.index("--steps-per-task") + 1] = "32"
    run(SCRIPT, *flags, "--reward-processing", "sign", "--run-dir", str(tmp_path / "run"))
    rows = read_metrics(str(tmp_path / "run"))
    assert len(rows) == 2 and all(abs(r["learned_reward_mean"]) <= 1 for r in rows)
    assert all(math.isfinite(r["value_loss"]) and r["entropy"] > 0 for r in rows)


def test_warm_start_wraps_a_fresh_adam_unless_told_to_keep_it(tmp_path):
    # 1 warm-start update, then TRAC: around a fresh Adam (torch's eps) by default, around the
    # warm-started Adam (eps 1e-5, its step count running on) with --no-warmstart-fresh-adam.
    flags = [*TINY[SCRIPT], "--optimizer", "trac", "--warmstart-steps", str(BATCH)]
    fresh = start(SCRIPT, *flags, "--run-dir", tmp_path / "fresh", stdout=None, stderr=None)
    kept = start(SCRIPT, *flags, "--no-warmstart-fresh-adam", "--run-dir", tmp_path / "kept", stdout=None, stderr=None)
    assert fresh.wait(timeout=300) == 0 and kept.wait(timeout=300) == 0
    steps_per_update = 1 * 2  # 1 epoch x 2 minibatches
    for name, steps, eps in (("fresh", (UPDATES - 1) * steps_per_update, 1e-8), ("kept", UPDATES * steps_per_update, 1e-5)):
        state = torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)["optimizer"]["base"]
        assert state["state"][0]["step"] == steps and state["param_groups"][0]["eps"] == eps, name
        assert read_metrics(str(tmp_path / name))[0]["scale"] is None


def test_raw_pixels_reach_the_network(tiny_runs, tmp_path):
    """--raw-pixels feeds the first convolution 0-255 floats, as the official code: the initial
    policy is then far from uniform, and the values far from 0."""
    script = load_script()
    args = script.Args(num_envs=2, preprocessing="deepmind")
    envs, obs = script.make_envs("up_n_down", args, np.random.default_rng(0))
    envs.close()
    assert obs.max() > 1
    for raw_pixels, first_conv_input_max in ((False, obs.max() / 255.0), (True, float(obs.max()))):
        agent = script.Agent(script.OBS_SHAPES[args.preprocessing], 6, raw_pixels)
        seen = []
        agent.network[0].conv.register_forward_pre_hook(lambda module, inputs: seen.append(inputs[0].max().item()))
        agent.get_action_and_value(torch.as_tensor(obs))
        assert seen == [pytest.approx(first_conv_input_max)]
    # The same through the script: at the same seed, the first update's policy is no longer uniform.
    run(SCRIPT, *TINY[SCRIPT], "--optimizer", "adam", "--raw-pixels", "--run-dir", str(tmp_path / "raw"))
    unit, raw = read_metrics(tiny_runs["adam"])[0], read_metrics(str(tmp_path / "raw"))[0]
    assert unit["entropy"] > math.log(6) - 0.01 > raw["entropy"], (unit["entropy"], raw["entropy"])
    assert raw["value_loss"] > 100 * unit["value_loss"]


# Runs the script with ale-py's vector env recording, into EVENTS, each reset and each step's
# rewards and episode ends (terminated or truncated).
RECORDING_RUN = """
import json, os, runpy, sys
from ale_py.vector_env import AtariVectorEnv
events, reset, step = [], AtariVectorEnv.reset, AtariVectorEnv.step
def recorded_reset(self, **kwargs):
    events.append("reset")
    return reset(self, **kwargs)
def recorded_step(self, actions):
    obs, rewards, terminated, truncated, info = step(self, actions)
    events.append([rewards.tolist(), (terminated | truncated).tolist()])
    return obs, rewards, terminated, truncated, info
AtariVectorEnv.reset, AtariVectorEnv.step = recorded_reset, recorded_step
sys.argv = sys.argv[1:]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
finally:
    with open(os.environ["EVENTS"], "w") as f:
        json.dump(events, f)
"""


def spliced_returns(events, num_steps, zero_at_reset=False):
    """The official logger's returns per rollout: each env sums its rewards until an episode end,
    through resets (unless zero_at_reset), rollouts and games."""
    running, finished, per_rollout, steps = np.zeros(2), [], [], 0
    for event in events:
        if event == "reset":
            running[:] = 0.0 if zero_at_reset else running
            continue
        rewards, dones = np.array(event[0]), np.array(event[1])
        running += rewards
        finished += running[dones].tolist()
        running[dones] = 0.0
        steps += 1
        if steps % num_steps == 0:
            per_rollout.append(finished)
            finished = []
    return per_rollout


def test_reset_every_rollout_restarts_the_games_and_splices_the_returns(tmp_path):
    # Random play first scores after about 25 steps. 144-frame (36-step) episodes in 64-step rollouts:
    # each rollout ends an episode and cuts the next one after 28 steps, which may have scored.
    flags = [*TINY[SCRIPT], "--optimizer", "adam", "--reset-every-rollout", "--run-dir", str(tmp_path / "run")]
    for flag, value in (("--max-episode-frames", "144"), ("--num-steps", "64"), ("--steps-per-task", "256")):
        flags[flags.index(flag) + 1] = value
    events_path = str(tmp_path / "events.json")
    result = subprocess.run(
        [sys.executable, "-c", RECORDING_RUN, str(REPO / SCRIPT), *flags],
        capture_output=True,
        text=True,
        timeout=300,
        env={**ENV, "EVENTS": events_path},
        cwd=REPO,
    )
    assert result.returncode == 0, result.stderr
    with open(events_path) as f:
        events = json.load(f)
    rows = read_metrics(str(tmp_path / "run"))
    # Every rollout starts with a reset of the games (the first of each game's rollouts, by building its envs).
    updates = 4  # 2 tasks x 256 // 128
    assert len(events) == updates * (1 + 64)
    assert [i for i, event in enumerate(events) if event == "reset"] == [65 * update for update in range(updates)]
    expected = spliced_returns(events, 64)
    assert [r["episodes"] for r in rows] == [len(returns) for returns in expected]
    assert all(r["episodes"] > 0 for r in rows)
    for row, returns in zip(rows, expected):
        assert row["episode_return"] == pytest.approx(sum(returns) / len(returns))
    # Not vacuous: returns that restarted at each reset would have been logged otherwise.
    assert spliced_returns(events, 64, zero_at_reset=True) != expected
