"""Tests of ppo_procgen_lifelong.py: tiny CPU runs of the real script, plus its env builder in-process."""

import json
import math
import os
import signal
import sys
import time
import zlib

import numpy as np
import pytest
import torch

from run_files import (  # noqa: E402
    REPO,
    TINY,
    cumulative_reward,
    finish,
    read_metrics,
    read_summary,
    start,
    task_mean_returns,
    untimed,
    wandb_run_ids,
)

SCRIPT = "ppo_procgen_lifelong.py"
GAME = "chaser"
# The sizes of TINY[SCRIPT], which the tests' arithmetic uses.
NUM_ENVS, NUM_STEPS = 2, 32
BATCH = NUM_ENVS * NUM_STEPS
UPDATES_PER_TASK, NUM_TASKS = 3, 2


def first_frame_fingerprint(level):
    """The first frame of `level`, built straight from procgen, independently of the script."""
    from procgen import ProcgenEnv

    envs = ProcgenEnv(num_envs=1, env_name=GAME, num_levels=1, start_level=level, distribution_mode="hard")
    fingerprint = zlib.crc32(envs.reset()["rgb"][0].tobytes())
    envs.env.close()
    return fingerprint


def check_run(run_dir, rows, summary, optimizer, completed=True):
    """metrics.jsonl is one line per update with the schedule's fields; summary.json agrees with it."""
    assert [r["update"] for r in rows] == list(range(1, len(rows) + 1))
    for r in rows:
        assert r["global_step"] == r["update"] * BATCH
        assert r["task"] == (r["update"] - 1) // UPDATES_PER_TASK
        assert r["level"] == 20 + r["task"]
        assert ("obs_fingerprint" in r) == ((r["update"] - 1) % UPDATES_PER_TASK == 0)
        assert r["learning_rate"] == 1e-3
        for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac"):
            assert math.isfinite(r[key]), (key, r)
        assert 0 < r["entropy"] <= math.log(15) + 1e-6
        assert (r["episode_return"] is None) == (r["episodes"] == 0)
    assert summary["script"] == "ppo_procgen_lifelong.py"
    assert summary["env_id"] == GAME and summary["optimizer"] == optimizer and summary["seed"] == 1
    assert summary["num_tasks"] == NUM_TASKS and summary["steps_per_task"] == BATCH * UPDATES_PER_TASK
    assert summary["updates"] == len(rows)
    assert summary["total_timesteps"] == len(rows) * BATCH
    assert summary["completed"] is completed
    assert math.isclose(summary["cumulative_reward"], cumulative_reward(rows), rel_tol=1e-9, abs_tol=1e-9)
    expected = task_mean_returns(rows, NUM_TASKS)  # None for a task without a finished episode
    assert [mean is None for mean in summary["task_mean_return"]] == [mean is None for mean in expected]
    assert all(
        math.isclose(got, mean, rel_tol=1e-9) for got, mean in zip(summary["task_mean_return"], expected) if mean is not None
    )
    assert summary["final_scale"] == rows[-1]["scale"]
    assert summary["wall_time_s"] > 0 and summary["sps"] > 0
    assert summary["args"]["num_envs"] == NUM_ENVS and summary["args"]["env_id"] == GAME


def test_env_levels_differ_and_rebuilding_does_not_leak():
    sys.path.insert(0, str(REPO))
    import ppo_procgen_lifelong as script

    args = script.Args(env_id=GAME, num_envs=2, first_level=20)

    def first_frames(task, update):  # the update the env is built at sets its seed
        envs = script.make_env(args, task, update)
        frames = envs.reset()["rgb"]
        script.close_env(envs)
        return frames

    level20, level20_other_seed, level21 = first_frames(0, 1), first_frames(0, 2), first_frames(1, 1)
    assert level20.shape == (2, 64, 64, 3) and level20.dtype.name == "uint8"
    assert (level20[0] == level20[1]).all(), "both envs play the same single level"
    assert (level20 == level20_other_seed).all(), "the level, not the env seed, fixes the first frame"
    assert (level20 != level21).any(), "task 1 plays another level"

    def threads():
        return len(os.listdir("/proc/self/task"))

    def rss_mib():
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024

    kept = []
    for i in range(110):
        if i == 10:
            threads_before, rss_before = threads(), rss_mib()
        envs = script.make_env(args, i % 45, i)
        envs.reset()
        envs.step(np.array([0, 1]))
        script.close_env(envs)
        # Kept alive on purpose: only an explicit close (not garbage collection) frees the C++ env here.
        # An open 2-env game holds 4 threads and ~1 MiB, so 100 unclosed ones would show clearly.
        kept.append(envs)
    assert threads() <= threads_before + 2
    assert rss_mib() - rss_before < 20


def test_trac_warmstart_runs_are_deterministic_and_consistent(tmp_path):
    run_a, run_b, run_official = tmp_path / "a", tmp_path / "b", tmp_path / "official"
    flags = [*TINY[SCRIPT], "--optimizer", "trac", "--warmstart-steps", str(BATCH)]
    processes = [
        start(SCRIPT, "--run-dir", run_a, *flags),
        start(SCRIPT, "--run-dir", run_b, *flags),
        start(SCRIPT, "--run-dir", run_official, *flags, "--normalizer-reset-every-rollout"),
    ]
    fingerprints = {20: first_frame_fingerprint(20), 21: first_frame_fingerprint(21)}
    for process in processes:
        rc, stdout, stderr = finish(process)
        assert rc == 0, stderr
        assert stderr == "", "procgen/gym banners and warnings are silenced"
    rows_a, rows_b = read_metrics(run_a), read_metrics(run_b)
    assert len(rows_a) == UPDATES_PER_TASK * NUM_TASKS
    check_run(run_a, rows_a, read_summary(run_a), "trac")
    # Warm start: plain Adam for the first BATCH steps (update 1), TRAC after.
    assert rows_a[0]["scale"] is None
    assert all(isinstance(r["scale"], float) and math.isfinite(r["scale"]) for r in rows_a[1:])
    assert len({r["scale"] for r in rows_a[1:]}) > 1, "TRAC's scale moves"
    assert any(r["episode_return"] is not None for r in rows_a), "the run must see episodes for the checks to bite"
    assert rows_a[0]["obs_fingerprint"] == fingerprints[20]
    assert rows_a[UPDATES_PER_TASK]["obs_fingerprint"] == fingerprints[21] != fingerprints[20]
    assert untimed(rows_a) == untimed(rows_b)
    summary_b = read_summary(run_b)
    assert summary_b["cumulative_reward"] == read_summary(run_a)["cumulative_reward"]
    # After the warm start TRAC wraps a fresh Adam with torch's eps, as the official code: its step
    # count leaves out the warm-start update's steps.
    trac_state = torch.load(run_a / "checkpoint.pt", weights_only=True)["optimizer"]
    steps_per_update = 3 * 2  # 3 epochs x 2 minibatches
    assert trac_state["base"]["state"][0]["step"] == (len(rows_a) - 1) * steps_per_update
    assert trac_state["base"]["param_groups"][0]["eps"] == 1e-8
    assert summary_b["args"]["gamma"] == 0.999 and summary_b["args"]["reward_processing"] == "normalize"
    # The normalizer starts afresh at each level: at the end it has seen the last task's steps only
    # (one batch of returns, one per env, per step).
    normalizer = torch.load(run_a / "checkpoint.pt", weights_only=True)["reward_normalizer"]
    assert normalizer["count"] == pytest.approx(1e-4 + UPDATES_PER_TASK * NUM_STEPS * NUM_ENVS)
    # PPO learned from the normalized rewards, not the raw ones (which metrics and summary keep).
    assert any(r["raw_reward_mean"] != 0 for r in rows_a)
    assert all(abs(r["learned_reward_mean"]) <= 10 for r in rows_a)
    assert any(r["learned_reward_mean"] != pytest.approx(r["raw_reward_mean"]) for r in rows_a if r["raw_reward_mean"])
    # The official normalizer zeroes its running returns at every rollout: the first update that differs
    # is a task's second or later, over the same steps (same raw rewards), learned with other scales.
    rows_official = untimed(read_metrics(run_official))
    first = next(i for i, (a, b) in enumerate(zip(untimed(rows_a), rows_official)) if a != b)
    assert first % UPDATES_PER_TASK != 0
    assert rows_official[first]["raw_reward_mean"] == rows_a[first]["raw_reward_mean"]
    assert rows_official[first]["learned_reward_mean"] != rows_a[first]["learned_reward_mean"]


def test_adam_run_and_bad_flags_fail_fast(tmp_path):
    adam = start(
        SCRIPT,
        "--run-dir",
        tmp_path / "adam",
        *TINY[SCRIPT],
        "--optimizer",
        "adam",
        "--distribution-mode",
        "hard",
        "--reward-processing",
        "raw",
    )
    bad_flags = {
        "game": ["--env-id", "pong"],
        "minibatches": ["--num-envs", "2", "--num-steps", "5", "--num-minibatches", "4"],
        "zero envs": ["--num-envs", "0"],
        "negative tasks": ["--num-tasks", "-1"],
        "short task": ["--num-envs", "4", "--num-steps", "64", "--steps-per-task", "100"],
        "warmstart with adam": ["--optimizer", "adam", "--warmstart-steps", "1000"],
    }
    failing = {
        name: start(SCRIPT, "--run-dir", tmp_path / name.replace(" ", "_"), *flags) for name, flags in bad_flags.items()
    }
    for name, process in failing.items():
        rc, stdout, stderr = finish(process)
        assert rc == 2, name
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (name, stderr)
        assert not (tmp_path / name.replace(" ", "_")).exists(), f"{name}: nothing may start"

    rc, stdout, stderr = finish(adam)
    assert rc == 0, stderr
    rows = read_metrics(tmp_path / "adam")
    # --reward-processing raw: PPO learns from the rewards as the game gives them.
    assert all(r["learned_reward_mean"] == pytest.approx(r["raw_reward_mean"]) for r in rows)
    adam_state = torch.load(tmp_path / "adam" / "checkpoint.pt", weights_only=True)["optimizer"]
    assert adam_state["param_groups"][0]["eps"] == 1e-5
    assert len(rows) == UPDATES_PER_TASK * NUM_TASKS
    check_run(tmp_path / "adam", rows, read_summary(tmp_path / "adam"), "adam")
    assert all(r["scale"] is None for r in rows)
    assert any(r["approx_kl"] > 0 for r in rows), "Adam moves the policy"


# The handlers are the shared bookkeeping block's: the control tests cover SIGINT, this one that the
# level schedule and the W&B run come through an interruption.
def test_sigterm_with_wandb_then_resume_completes_the_schedule(tmp_path):
    stop_signal, track, run_dir = signal.SIGTERM, True, tmp_path / "run"
    updates_per_task = 4
    flags = [
        *TINY[SCRIPT],
        "--steps-per-task",
        str(BATCH * updates_per_task),
        "--optimizer",
        "trac",
        "--checkpoint-every",
        "0",
        "--track",
    ]
    process = start(SCRIPT, "--run-dir", run_dir, *flags)
    metrics = run_dir / "metrics.jsonl"
    deadline = time.time() + 90
    while not (metrics.exists() and metrics.read_text().count("\n") >= 1):
        assert process.poll() is None and time.time() < deadline, "the run should still be going"
        time.sleep(0.05)
    process.send_signal(stop_signal)
    rc, stdout, stderr = finish(process)
    assert rc == 128 + stop_signal, stderr
    assert f"notice: {signal.Signals(stop_signal).name}: stopping after this update" in stderr
    assert "interrupted after update" in stderr
    summary = read_summary(run_dir)
    interrupted_at = summary["updates"]
    assert summary["completed"] is False and 1 <= interrupted_at < updates_per_task * NUM_TASKS
    assert (run_dir / "checkpoint.pt").exists(), "Ctrl-C saves a checkpoint even with --checkpoint-every 0"
    assert len(read_metrics(run_dir)) == interrupted_at

    # What a hard kill after the checkpoint could leave: a later line and a torn one. Both get recomputed.
    with open(metrics, "a") as f:
        f.write(json.dumps({"update": interrupted_at + 1, "bogus": True}) + "\n")
        f.write('{"update": ')
    rc, stdout, stderr = finish(start(SCRIPT, "--run-dir", run_dir, "--resume", str(run_dir), "--no-cuda"))
    assert rc == 0, stderr
    rows = read_metrics(run_dir)
    assert [r["update"] for r in rows] == list(range(1, updates_per_task * NUM_TASKS + 1))
    assert not any("bogus" in r for r in rows)
    assert all(r["global_step"] == r["update"] * BATCH for r in rows)
    summary = read_summary(run_dir)
    assert summary["completed"] is True and summary["updates"] == updates_per_task * NUM_TASKS
    assert summary["args"]["num_envs"] == NUM_ENVS
    assert all(isinstance(r["scale"], float) for r in rows)
    if track:  # the resumed session logs to the first one's W&B run
        run_id = torch.load(run_dir / "checkpoint.pt", weights_only=True)["wandb_run_id"]
        assert wandb_run_ids(run_dir) == [run_id, run_id]
    cumulative, most_recent = 0.0, 0.0
    for r in rows:
        most_recent = r["episode_return"] if r["episode_return"] is not None else most_recent
        cumulative += most_recent
    assert math.isclose(summary["cumulative_reward"], cumulative, rel_tol=1e-9, abs_tol=1e-9)
    assert summary["final_scale"] == rows[-1]["scale"]


def test_reward_normalizer_matches_a_hand_computation():
    sys.path.insert(0, str(REPO))
    import ppo_procgen_lifelong as script

    normalizer = script.RewardNormalizer(2)
    # A few steps with episode ends, a long steady stretch, then a reward far beyond the returns' spread.
    rewards = [np.array([1.0, 0.0]), np.array([0.0, 10.0]), np.array([2.0, 0.0])] + [np.array([1.0, 1.0])] * 200
    dones = [np.array([False, False]), np.array([True, False]), np.array([False, False])] + [np.array([False, False])] * 200
    rewards.append(np.array([1000.0, 0.0]))
    dones.append(np.array([False, True]))
    returns, mean, var, count = np.zeros(2), 0.0, 1.0, 1e-4
    for reward, done in zip(rewards, dones):
        returns = 0.99 * returns + reward
        # the running variance of every env's discounted return so far, over all steps
        batch_mean, batch_var = returns.mean(), returns.var()
        total = count + 2
        var = (var * count + batch_var * 2 + (batch_mean - mean) ** 2 * count * 2 / total) / total
        mean, count = mean + (batch_mean - mean) * 2 / total, total
        expected = np.clip(reward / np.sqrt(var + 1e-8), -10, 10)
        np.testing.assert_allclose(normalizer(reward, done), expected, rtol=1e-12)
        returns[done] = 0.0
    assert np.array_equal(normalizer.returns, returns) and normalizer.returns[1] == 0.0
    assert np.abs(expected).max() == 10.0  # the clip bit on the big reward


def test_heads_are_orthogonal_with_the_official_gains():
    sys.path.insert(0, str(REPO))
    import ppo_procgen_lifelong as script

    torch.manual_seed(0)
    agent = script.Agent((64, 64, 3), 15)
    actor, critic = agent.actor.weight.detach(), agent.critic.weight.detach()
    assert torch.allclose(actor @ actor.T, 0.01**2 * torch.eye(15), atol=1e-9)
    assert torch.allclose(critic @ critic.T, torch.ones(1, 1), atol=1e-6)
    assert agent.actor.bias.abs().max() == 0 and agent.critic.bias.abs().max() == 0
    assert agent.network[5].in_features == 32 * 8 * 8
    assert script.Args().gamma == 0.999 and script.Args().reward_processing == "normalize"
