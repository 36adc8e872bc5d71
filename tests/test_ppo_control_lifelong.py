"""Tests for ppo_control_lifelong.py: tiny real runs as subprocesses, plus a few of its functions.

Runs are a few updates long with episodes cut at 50 steps, and each run checks several things
(most of the time goes into starting Python and importing torch).
"""

import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from run_files import (
    REPO,
    TINY,
    cumulative_reward,
    read_metrics,
    read_summary,
    run,
    start,
    task_mean_returns,
    untimed,
    wandb_run_ids,
)

SCRIPT = "ppo_control_lifelong.py"
sys.path.insert(0, str(REPO))
import ppo_control_lifelong as script  # noqa: E402  (its run lives under __main__, importing is free)

# The reference run that determinism and both resume paths compare against.
REFERENCE = [*TINY[SCRIPT], "--optimizer", "trac", "--num-tasks", "3", "--updates-per-task", "6"]
REFERENCE_UPDATES = 18


# --track without network or login: W&B writes its runs under <run dir>/wandb/offline-run-<time>-<id>.


def check_summary_matches_metrics(run_dir, num_tasks, updates_per_task, completed=True):
    rows, summary = read_metrics(run_dir), read_summary(run_dir)
    updates = len(rows)
    assert [row["update"] for row in rows] == list(range(1, updates + 1))
    assert [row["task"] for row in rows] == [(u - 1) // updates_per_task for u in range(1, updates + 1)]
    assert summary["completed"] is completed
    assert summary["updates"] == updates
    assert summary["num_tasks"] == num_tasks and summary["updates_per_task"] == updates_per_task
    assert summary["total_timesteps"] == rows[-1]["global_step"] == sum(row["batch_size"] for row in rows)
    assert summary["cumulative_reward"] == pytest.approx(cumulative_reward(rows))
    assert summary["task_mean_return"] == pytest.approx(task_mean_returns(rows, num_tasks))
    assert summary["final_scale"] == rows[-1]["scale"]
    assert summary["script"] == "ppo_control_lifelong.py"
    for row in rows:
        for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac"):
            assert math.isfinite(row[key]), (key, row)
    return rows, summary


def task_first_rows(rows, updates_per_task):
    return [row for row in rows if (row["update"] - 1) % updates_per_task == 0]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    run(SCRIPT, "--run-dir", run_dir, *REFERENCE)
    return run_dir


@pytest.fixture(scope="module")
def adam_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("adam") / "run"
    run(SCRIPT, "--run-dir", run_dir, *[f if f != "trac" else "adam" for f in REFERENCE])
    return run_dir


def load_checkpoint(run_dir):
    return torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)


def test_cartpole_trac_outputs_and_determinism(reference_run, tmp_path):
    rows, summary = check_summary_matches_metrics(reference_run, 3, 6)
    assert summary["optimizer"] == "trac" and summary["env_id"] == "CartPole-v1"
    assert summary["args"]["minibatch_size"] == 32 and summary["args"]["learning_rate"] == 0.01
    assert {row["task"] for row in rows} == {0, 1, 2}
    assert all(row["episodes"] == 2 for row in rows)  # episode mode: 2 complete episodes per update
    assert all(4 <= row["batch_size"] <= 100 for row in rows)  # each episode cut at 50 steps
    assert all(isinstance(row["scale"], float) and math.isfinite(row["scale"]) for row in rows)
    assert math.isfinite(summary["final_scale"])
    # The observation offset is logged on each task's first update only: zero, then fresh draws.
    firsts = task_first_rows(rows, 6)
    offsets = [row["obs_offset"] for row in firsts]
    assert all("obs_offset" not in row for row in rows if row not in firsts)
    assert offsets[0] == [0.0] * 4
    assert offsets[1] != offsets[2] and all(any(x != 0 for x in o) for o in offsets[1:])
    expected, _ = script.draw_task_shifts(script.Args(num_tasks=3, seed=1), 4)
    assert np.allclose(offsets, expected)

    # Same seed, same flags: the same metrics, timing aside.
    run(SCRIPT, "--run-dir", tmp_path / "again", *REFERENCE)
    assert untimed(read_metrics(tmp_path / "again")) == untimed(rows)


def test_cartpole_adam_sees_the_same_tasks(reference_run, adam_run):
    rows, summary = check_summary_matches_metrics(adam_run, 3, 6)
    assert all(row["scale"] is None for row in rows) and summary["final_scale"] is None
    trac_rows = read_metrics(reference_run)
    offsets = [r["obs_offset"] for r in task_first_rows(rows, 6)]
    assert offsets == [r["obs_offset"] for r in task_first_rows(trac_rows, 6)]
    # The first update's rollout comes before any optimizer step: both optimizers see the same episodes.
    assert rows[0]["episode_return"] == trac_rows[0]["episode_return"]


def test_acrobot_adam_crelu_layer_norm_l2_init(adam_run, tmp_path):
    flags = "--env-id Acrobot-v1 --optimizer adam --activation crelu --layer-norm --l2-init-coef 100 --num-tasks 2"
    run(SCRIPT, "--run-dir", tmp_path, *TINY[SCRIPT], *flags.split(), "--updates-per-task", "2")
    rows, summary = check_summary_matches_metrics(tmp_path, 2, 2)
    assert summary["env_id"] == "Acrobot-v1" and summary["final_scale"] is None
    assert rows[0]["obs_offset"] == [0.0] * 6 and any(x != 0 for x in rows[2]["obs_offset"])
    # A random policy hardly ever swings up within 50 steps: every episode is cut, -1 per step.
    assert all(row["batch_size"] == 100 and row["episode_return"] == -50.0 for row in rows)
    checkpoint = load_checkpoint(tmp_path)
    agent = checkpoint["agent"]
    # CReLU: 64-unit linear layers whose concatenated outputs are 128 wide; LayerNorm(64) before each activation.
    assert agent["policy.0.weight"].shape == (64, 6) and agent["policy.1.weight"].shape == (64,)
    assert agent["policy.3.weight"].shape == (64, 128) and agent["value.9.weight"].shape == (1, 128)

    def mean_squared_drift(checkpoint):
        params = list(checkpoint["agent"].values())
        total = sum(float(((p - p0) ** 2).sum()) for p, p0 in zip(params, checkpoint["l2_init_reference"]))
        return total / sum(p.numel() for p in params)

    # The L2-init term holds the weights near their start; plain Adam at lr 0.01 moves them far.
    assert mean_squared_drift(checkpoint) < 0.01 * mean_squared_drift(load_checkpoint(adam_run))


def test_mountaincar_trac_plays_capped_episodes_of_two_shifted_observations(tmp_path):
    flags = "--env-id MountainCar-v0 --optimizer trac --num-tasks 2 --updates-per-task 2"
    run(SCRIPT, "--run-dir", tmp_path, *TINY[SCRIPT], *flags.split())
    rows, summary = check_summary_matches_metrics(tmp_path, 2, 2)
    assert summary["env_id"] == "MountainCar-v0" and all(math.isfinite(row["scale"]) for row in rows)
    assert rows[0]["obs_offset"] == [0.0, 0.0] and len(rows[2]["obs_offset"]) == 2 and rows[2]["obs_offset"] != [0.0, 0.0]
    # The car cannot reach the flag within 50 steps from rest: every episode is cut, -1 per step.
    assert all(row["batch_size"] == 100 and row["episode_return"] == -50.0 for row in rows)
    assert load_checkpoint(tmp_path)["agent"]["policy.6.weight"].shape == (3, 128)  # push left, none, right


def test_acrobot_trac_weight_decay_uniform_shift(tmp_path):
    flags = "--env-id Acrobot-v1 --optimizer trac --weight-decay 0.5 --activation relu --shift-distribution uniform"
    run(
        SCRIPT,
        "--run-dir",
        tmp_path,
        *TINY[SCRIPT],
        *flags.split(),
        *"--shift-scale 0.5 --num-tasks 3 --updates-per-task 1".split(),
    )
    rows, _ = check_summary_matches_metrics(tmp_path, 3, 1)
    assert all(math.isfinite(row["scale"]) for row in rows)
    offsets = np.array([row["obs_offset"] for row in rows])
    assert (offsets[0] == 0).all() and (np.abs(offsets[1:]) <= 0.5).all() and (offsets[1] != offsets[2]).all()
    assert load_checkpoint(tmp_path)["optimizer"]["base"]["param_groups"][0]["weight_decay"] == 0.5  # TRAC(AdamW)


def initial_weights(obs_dim, num_actions, seed=1):
    """The networks a run starts from: the script seeds torch, then builds the agent first."""
    torch.manual_seed(seed)
    return [p.detach() for p in script.Agent(obs_dim, num_actions, script.Args()).parameters()]


def optimizer_steps(rows, first_update):
    return sum(5 * math.ceil(row["batch_size"] / 32) for row in rows if row["update"] >= first_update)


def test_lunarlander_trac_reset_on_shift(reference_run, tmp_path):
    flags = "--env-id LunarLander-v3 --optimizer trac --reset-on-shift --num-tasks 2 --updates-per-task 2"
    run(SCRIPT, "--run-dir", tmp_path, *TINY[SCRIPT], *flags.split())
    rows, summary = check_summary_matches_metrics(tmp_path, 2, 2)
    assert summary["env_id"] == "LunarLander-v3" and all(math.isfinite(row["scale"]) for row in rows)
    assert len(rows[0]["obs_offset"]) == 8
    checkpoint = load_checkpoint(tmp_path)
    trac_state = checkpoint["optimizer"]
    # Re-initialized at task 1's start: a new reference point (the new weights) and a new Adam.
    assert not torch.equal(trac_state["reference"][0], initial_weights(8, 4)[0])
    assert all(torch.equal(r, w) for r, w in zip(trac_state["reference"], checkpoint["l2_init_reference"]))
    assert trac_state["base"]["state"][0]["step"] == optimizer_steps(rows, first_update=3)
    # Without the reset, TRAC's reference stays the initial weights and Adam counts every step.
    plain = load_checkpoint(reference_run)["optimizer"]
    assert all(torch.equal(r, w) for r, w in zip(plain["reference"], initial_weights(4, 2)))
    assert plain["base"]["state"][0]["step"] == optimizer_steps(read_metrics(reference_run), first_update=1)


def test_lunarlander_adam_plasticity_injection_fixed_length_rollouts(tmp_path):
    flags = "--env-id LunarLander-v3 --optimizer adam --plasticity-injection --shift none --num-steps 32 --num-tasks 3"
    run(SCRIPT, "--run-dir", tmp_path, *TINY[SCRIPT], *flags.split(), "--updates-per-task", "2")
    rows, summary = check_summary_matches_metrics(tmp_path, 3, 2)
    assert summary["final_scale"] is None and all(row["scale"] is None for row in rows)
    assert all(row["batch_size"] == 64 for row in rows)  # 32 steps x 2 envs, whatever the episodes do
    assert all("obs_offset" not in row for row in rows)
    # Episodes span updates: some updates see none end (and count the last return), others do.
    assert any(row["episode_return"] is None for row in rows) and any(row["episodes"] > 0 for row in rows)
    agent = load_checkpoint(tmp_path)["agent"]
    # Two task starts after the first: two nested injections, each with a frozen copy of its fresh net at init.
    assert "policy.frozen.frozen.0.weight" in agent and "value.frozen.fresh_at_init.6.weight" in agent
    assert "policy.fresh.0.weight" in agent and "policy.frozen.frozen.frozen.0.weight" not in agent


def test_cartpole_trac_warmstart_gravity_shift(tmp_path):
    flags = "--env-id CartPole-v1 --optimizer trac --warmstart-updates 3 --shift gravity --num-tasks 3 --updates-per-task 2"
    result = run(SCRIPT, "--run-dir", tmp_path, *TINY[SCRIPT], *flags.split(), "--cuda")
    if not torch.cuda.is_available():
        assert "notice: CUDA not available, running on CPU" in result.stderr
    rows, _ = check_summary_matches_metrics(tmp_path, 3, 2)
    assert [row["scale"] is None for row in rows] == [True] * 3 + [False] * 3
    gravities = [row["gravity"] for row in task_first_rows(rows, 2)]
    assert gravities[0] == 9.8 and 50 < gravities[1] < 150 and 0.5 < gravities[2] < 1.5
    assert all("obs_offset" not in row for row in rows)
    # TRAC took over the warm-started Adam: its state counts the warm-start steps too.
    trac_state = load_checkpoint(tmp_path)["optimizer"]
    assert trac_state["base"]["state"][0]["step"] == optimizer_steps(rows, first_update=1)


@pytest.mark.parametrize(
    "args, message",
    [
        (dict(num_tasks=0), "--num-tasks must be at least 1"),
        (dict(minibatch_size=-1), "--minibatch-size must be at least 1"),
        (dict(learning_rate=-1e-3), "--learning-rate must be non-negative"),
        (dict(learning_rate=0.0), "--learning-rate 0 (a frozen initial policy) needs --optimizer adam"),
        (dict(optimizer="mechanic", trac_betas="0.9,0.99"), "--trac-betas needs --optimizer trac or trac-official"),
        (dict(trac_eps=0.0), "--trac-eps must be positive"),
        (dict(optimizer="trac-official", warmstart_updates=5), "cannot wrap the Adam that warmed up"),
        (dict(env_id="Pendulum-v1"), "unknown --env-id"),
        (dict(optimizer="trac-official", trac_sigma_init=1e-8), "--trac-sigma-init needs --optimizer trac"),
        (dict(optimizer="adam", trac_float32_erfi=True), "--trac-float32-erfi needs --optimizer trac"),
        (dict(trac_recover_base=True), "--trac-recover-base needs --trac-sigma-init above 0"),
        (dict(trac_sigma_init=math.inf), "--trac-sigma-init must be finite"),
        (dict(optimizer="adam", warmstart_updates=5), "--warmstart-updates needs --optimizer trac"),
        (dict(env_id="Acrobot-v1", shift="gravity"), "--shift gravity needs --env-id CartPole-v1"),
        (dict(reset_on_shift=True, plasticity_injection=True), "pick one"),
        (dict(shift_scale=1e308), "--shift-scale must be at most 1e30 (the observations are float32), got 1e+308"),
    ],
)
def test_validate_args_rejects(args, message):
    # A ValueError with a one-line reason, which parse_cli prints as the refusal (test_bad_flags_fail_fast_with_one_line)
    with pytest.raises(ValueError) as error:
        script.validate_args(script.Args(**args))
    assert message in str(error.value) and "\n" not in str(error.value)


def test_bad_flags_fail_fast_with_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    cases = [["--num-tasks", "0"], ["--resume", str(tmp_path / "empty")]]
    started = time.time()
    processes = [start(SCRIPT, "--run-dir", tmp_path / f"bad{i}", *flags) for i, flags in enumerate(cases)]
    for i, (flags, process) in enumerate(zip(cases, processes)):
        _, stderr = process.communicate(timeout=300)
        assert process.returncode != 0, flags
        assert len(stderr.strip().splitlines()) == 1 and stderr.startswith("error: "), (flags, stderr)
        assert not os.path.exists(tmp_path / f"bad{i}"), "failed after creating the run dir"
    assert time.time() - started < 120  # no env, no network: only the imports (slow on a busy machine)


def wait_for_lines(path, count, process, timeout=300):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if os.path.exists(path):
            with open(path) as f:
                if sum(1 for line in f if line.endswith("\n")) >= count:
                    return
        assert process.poll() is None, "the run ended before it could be interrupted"
        time.sleep(0.01)
    raise AssertionError(f"{path} never reached {count} lines")


@pytest.mark.parametrize(
    "stop_signal, track", [(signal.SIGINT, False), (signal.SIGTERM, True)], ids=["SIGINT", "SIGTERM with W&B"]
)
def test_ctrl_c_or_sigterm_then_resume_matches_uninterrupted(stop_signal, track, reference_run, tmp_path):
    flags = REFERENCE + ["--checkpoint-every", "0"] + (["--track"] if track else [])
    process = start(SCRIPT, "--run-dir", tmp_path, *flags)
    wait_for_lines(tmp_path / "metrics.jsonl", 1, process)
    process.send_signal(stop_signal)
    process.communicate(timeout=300)
    assert process.returncode == 128 + stop_signal
    summary = read_summary(tmp_path)
    assert summary["completed"] is False and 1 <= summary["updates"] < REFERENCE_UPDATES
    assert len(read_metrics(tmp_path)) == summary["updates"]
    assert load_checkpoint(tmp_path)["update"] == summary["updates"]  # saved although periodic checkpoints are off

    run(SCRIPT, "--run-dir", tmp_path, "--resume", str(tmp_path))
    rows, _ = check_summary_matches_metrics(tmp_path, 3, 6)
    assert len(rows) == REFERENCE_UPDATES
    assert untimed(rows) == untimed(read_metrics(reference_run))
    if track:  # the resumed session logs to the first one's W&B run
        run_id = load_checkpoint(tmp_path)["wandb_run_id"]
        assert wandb_run_ids(tmp_path) == [run_id, run_id]


def test_hard_kill_then_resume_from_periodic_checkpoint(reference_run, tmp_path):
    flags = [*REFERENCE, "--checkpoint-every", "4"]
    process = start(SCRIPT, "--run-dir", tmp_path, *flags, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for_lines(tmp_path / "metrics.jsonl", 6, process)
    process.kill()
    process.wait(timeout=60)
    assert read_summary(tmp_path)["completed"] is False
    # Lines past the last checkpoint are there; resuming drops and recomputes them.
    assert len(read_metrics(tmp_path)) > load_checkpoint(tmp_path)["update"]

    run(SCRIPT, "--run-dir", tmp_path, "--resume", str(tmp_path))
    rows, _ = check_summary_matches_metrics(tmp_path, 3, 6)
    assert untimed(rows) == untimed(read_metrics(reference_run))


# The script's pieces, imported (its run is under __main__).


def test_plasticity_injection_leaves_outputs_unchanged():
    torch.manual_seed(0)
    args = script.Args()
    agent = script.Agent(4, 2, args)
    x = torch.randn(16, 4)
    before = agent.policy(x).detach(), agent.value(x).detach()
    agent.inject_plasticity(4, 2, args)
    assert torch.allclose(agent.policy(x), before[0], atol=1e-6)
    assert torch.allclose(agent.value(x), before[1], atol=1e-6)
    fresh = sum(p.numel() for p in script.make_mlp(4, 2, args).parameters()) + sum(
        p.numel() for p in script.make_mlp(4, 1, args).parameters()
    )
    assert sum(p.numel() for p in agent.trainable_parameters()) == fresh


def test_gae_bootstraps_truncation_but_not_termination():
    rewards = torch.ones(2, 1)
    values = torch.zeros(2, 1)
    next_values = torch.full((2, 1), 10.0)
    dones = torch.tensor([[0.0], [1.0]])
    terminal = script.compute_gae(rewards, values, next_values, torch.tensor([[0.0], [1.0]]), dones, 0.9, 1.0)
    truncated = script.compute_gae(rewards, values, next_values, torch.zeros(2, 1), dones, 0.9, 1.0)
    assert terminal[1, 0] == pytest.approx(1.0) and truncated[1, 0] == pytest.approx(1.0 + 0.9 * 10.0)
    # The step before reads V(s') = 10 either way, then the recursion adds the next step's advantage.
    assert terminal[0, 0] == pytest.approx(1.0 + 9.0 + 0.9 * 1.0)
    assert truncated[0, 0] == pytest.approx(1.0 + 9.0 + 0.9 * 10.0)


def test_task_shifts_depend_on_the_seed_only():
    first, _ = script.draw_task_shifts(script.Args(seed=3), 4)
    again, _ = script.draw_task_shifts(script.Args(seed=3, optimizer="adam", activation="crelu"), 4)
    other, _ = script.draw_task_shifts(script.Args(seed=4), 4)
    assert first.shape == (10, 4) and (first[0] == 0).all()
    assert (first == again).all() and (first[1:] != other[1:]).all()
    assert 1.0 < first[1:].std() < 3.0  # Normal(0, 2)
    _, gravities = script.draw_task_shifts(script.Args(shift="gravity"), 4)
    assert gravities[0] == 9.8 and (gravities[1::2] > 50).all() and (gravities[2::2] < 2).all()


def test_reward_to_go_is_the_reference_codes_value_target():
    gamma = 0.5
    # Column 0: an episode that terminates at t=1, then one the rollout cuts at t=3.
    # Column 1: an episode truncated by the time limit at t=2 (bootstrapped), then one step that terminates.
    rewards = torch.tensor([[1.0, 1.0], [2.0, 2.0], [4.0, 4.0], [8.0, 8.0]])
    next_values = torch.full((4, 2), 100.0)
    terminated = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    dones = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    returns = script.discounted_reward_to_go(rewards, next_values, terminated, dones, gamma)
    cut = 4 + gamma * (8 + gamma * 100)  # the rollout's end bootstraps with V
    assert returns[:, 0].tolist() == [1 + gamma * 2, 2, cut, 8 + gamma * 100]
    truncated = 4 + gamma * 100
    assert returns[:, 1].tolist() == [1 + gamma * (2 + gamma * truncated), 2 + gamma * truncated, truncated, 8]
    # Unlike the lambda-return, it does not depend on V anywhere else: values enter only at the cuts.
    other = script.discounted_reward_to_go(
        rewards, next_values * torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0]]), terminated, dones, gamma
    )
    assert torch.equal(other, returns)


def assert_killed_run_resumes_bit_for_bit(run_dir, flags, rows):
    """Kill -9 the run of these flags after its checkpoint at update 2, resume it: the rows of the uninterrupted run."""
    flags = [*flags, "--checkpoint-every", "2"]
    process = start(SCRIPT, "--run-dir", run_dir, *flags, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for_lines(run_dir / "metrics.jsonl", 3, process)
    process.kill()
    process.wait(timeout=60)
    run(SCRIPT, "--run-dir", run_dir, "--resume", str(run_dir))
    assert untimed(read_metrics(run_dir)) == untimed(rows)


@pytest.mark.parametrize("store_delta", [False, True], ids=["recovered displacement", "stored displacement"])
def test_mechanic_logs_its_scale_and_resumes_bit_for_bit(store_delta, tmp_path):
    flags = [*TINY[SCRIPT], *"--env-id CartPole-v1 --optimizer mechanic --num-tasks 2 --updates-per-task 3".split()]
    flags += ["--mechanic-store-delta"] if store_delta else []
    run(SCRIPT, "--run-dir", tmp_path / "whole", *flags)
    rows, summary = check_summary_matches_metrics(tmp_path / "whole", 2, 3)
    assert summary["optimizer"] == "mechanic" and summary["args"]["mechanic_store_delta"] is store_delta
    if store_delta:  # the displacement is stored, so the run differs from the default one from update 2 on
        default = tmp_path / "default"
        run(SCRIPT, "--run-dir", default, *[f for f in flags if f != "--mechanic-store-delta"])
        assert [r["scale"] for r in read_metrics(default)] != [r["scale"] for r in rows]
    assert all(isinstance(row["scale"], float) and row["scale"] > 0 for row in rows)  # Mechanic's sum of s
    assert len({row["scale"] for row in rows}) == len(rows)
    assert_killed_run_resumes_bit_for_bit(tmp_path / "killed", flags, rows)


def test_trac_official_is_the_authors_package_logs_its_scale_and_clips_and_resumes_bit_for_bit(tmp_path):
    flags = [*TINY[SCRIPT], *"--env-id LunarLander-v3 --optimizer trac-official --num-tasks 2 --updates-per-task 3".split()]
    run(SCRIPT, "--run-dir", tmp_path / "whole", *flags)
    rows, summary = check_summary_matches_metrics(tmp_path / "whole", 2, 3)
    assert summary["optimizer"] == "trac-official" and summary["code"]["packages"]["trac-optimizer"] == "0.0.2"
    assert sorted(os.listdir(tmp_path / "whole")) == ["checkpoint.pt", "metrics.jsonl", "summary.json"]  # no step log
    assert all(isinstance(row["scale"], float) for row in rows) and len({row["scale"] for row in rows}) == len(rows)
    for row in rows:
        assert isinstance(row["scale_clips"], int) and 0 <= row["scale_clips"], row
        if row["scale"] <= 0:
            assert row["scale_clips"] >= 1, row
    checkpoint = torch.load(tmp_path / "whole" / "checkpoint.pt", weights_only=True)
    assert checkpoint["optimizer"]["_trac"]["iter_count"] == sum(-(-row["batch_size"] // 32) * 5 for row in rows)
    ours = tmp_path / "ours"  # the same seed and Adam, our TRAC: another S from the first update on
    run(SCRIPT, "--run-dir", ours, *[("trac" if flag == "trac-official" else flag) for flag in flags])
    assert [row["scale"] for row in read_metrics(ours)][0] != rows[0]["scale"]
    assert_killed_run_resumes_bit_for_bit(tmp_path / "killed", flags, rows)


def test_trac_betas_and_eps_reach_trac_in_every_construction(tmp_path):
    args = script.Args(trac_betas="0.9,0.99,0.999", trac_eps=1e-4)
    agent = script.Agent(4, 2, args)
    built = script.make_optimizer(agent, args, use_trac=True)
    warmed_up = torch.optim.Adam(agent.parameters())
    warm_started = script.make_optimizer(agent, args, use_trac=True, warmed_up=warmed_up)
    assert warm_started.base is warmed_up
    for optimizer in (built, warm_started):
        assert optimizer.betas == (0.9, 0.99, 0.999) and optimizer.eps == 1e-4
    official = script.make_optimizer(agent, script.Args(optimizer="trac-official", trac_betas="0.9,0.99"), False)
    for p in agent.parameters():
        p.grad = torch.ones_like(p)
    official.step()
    assert official.state["_trac"]["betas"].tolist() == pytest.approx([0.9, 0.99])
    flags = [*TINY[SCRIPT], *"--env-id CartPole-v1 --num-tasks 2 --updates-per-task 2".split()]
    run(SCRIPT, "--run-dir", tmp_path / "default", *flags)
    run(SCRIPT, "--run-dir", tmp_path / "three", *flags + ["--trac-betas", "0.9,0.99,0.999", "--trac-eps", "1e-4"])
    assert read_summary(tmp_path / "three")["args"]["trac_betas"] == "0.9,0.99,0.999"
    scales = [[row["scale"] for row in read_metrics(tmp_path / name)] for name in ("default", "three")]
    assert scales[0] != scales[1] and all(abs(s) > 1e-6 for s in scales[1])  # eps 1e-4 sets S's size, not 1e-8


def scales_on_a_shifting_regression(make_optimizer, steps=60):
    """S after each of `steps` Adam-lr-0.01 steps on a small regression whose target grows every 20 steps."""
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    optimizer, generator, scales = make_optimizer(model.parameters()), torch.Generator().manual_seed(1), []
    for step in range(steps):
        x = torch.randn(32, 4, generator=generator)
        loss = ((model(x) - x.sum(1, keepdim=True) * (1 + step // 20)) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        scales.append(script.scale_and_clips(optimizer)[0])
    return scales


def test_the_packages_three_departures_switched_on_in_ours_give_the_packages_scale():
    defaults = script.Args()
    package = scales_on_a_shifting_regression(
        lambda params: script.official_trac(torch.optim.Adam, script.parse_betas(defaults.trac_betas), 1e-8)(params, lr=0.01)
    )

    def largest_relative_gap(**departures):
        args = script.Args(optimizer="trac", **departures)
        script.validate_args(args)
        ours = scales_on_a_shifting_regression(lambda params: script.our_trac(torch.optim.Adam(params, lr=0.01), args))
        return max(abs(a - b) / abs(b) for a, b in zip(ours, package))

    all_three = dict(trac_recover_base=True, trac_sigma_init=1e-8, trac_float32_erfi=True)
    assert largest_relative_gap(**all_three) < 3e-3  # float32 arithmetic apart, the same algorithm
    assert largest_relative_gap() > 1 and largest_relative_gap(trac_sigma_init=1e-8, trac_float32_erfi=True) > 1
    assert largest_relative_gap(trac_recover_base=True, trac_sigma_init=1e-8) > 0.03  # the erfi is the rest
    assert type(script.our_trac(torch.optim.Adam(torch.nn.Linear(2, 1).parameters()), defaults)) is script.TRAC


def test_trac_with_the_packages_departures_runs_and_resumes_bit_for_bit(tmp_path):
    departures = "--trac-recover-base --trac-sigma-init 1e-8 --trac-float32-erfi"
    flags = [*TINY[SCRIPT], *f"--env-id CartPole-v1 --num-tasks 2 --updates-per-task 3 {departures}".split()]
    run(SCRIPT, "--run-dir", tmp_path / "whole", *flags)
    rows, summary = check_summary_matches_metrics(tmp_path / "whole", 2, 3)
    assert summary["args"]["trac_recover_base"] is True and summary["args"]["trac_sigma_init"] == 1e-8
    assert all(math.isfinite(row["scale"]) for row in rows)
    run(SCRIPT, "--run-dir", tmp_path / "ours", *flags[: -len(departures.split())])
    assert [row["scale"] for row in read_metrics(tmp_path / "ours")] != [row["scale"] for row in rows]
    assert_killed_run_resumes_bit_for_bit(tmp_path / "killed", flags, rows)


def test_learning_rate_0_is_a_frozen_initial_policy(tmp_path):
    flags = [
        *TINY[SCRIPT],
        *"--env-id Acrobot-v1 --optimizer adam --learning-rate 0 --num-tasks 2 --updates-per-task 2".split(),
    ]
    flags += ["--seed", "3"]
    run(SCRIPT, "--run-dir", tmp_path / "frozen", *flags)
    torch.manual_seed(3)  # as the script, before it builds the networks
    initial = script.Agent(6, 3, script.Args(env_id="Acrobot-v1")).state_dict()
    final = torch.load(tmp_path / "frozen" / "checkpoint.pt", weights_only=True)["agent"]
    assert initial.keys() == final.keys() and all(torch.equal(initial[k], final[k]) for k in initial)
    assert all(row["scale"] is None and row["scale_clips"] is None for row in read_metrics(tmp_path / "frozen"))


def test_logits_that_are_not_finite_name_their_cause():
    # The input's fault (an observation past float32's range) or the updates' (weights grown until the forward
    # pass overflows): the one-line error says which, and how large the weights are.
    agent = script.Agent(4, 2, script.Args())
    error = script.nonfinite_logits(torch.tensor([[1.0, float("inf"), 0.0, 0.0]]), agent)
    assert str(error) == "the observations are not finite in float32 (they overflow it: not the updates' fault)"
    with torch.no_grad():
        next(agent.parameters()).fill_(3e30)
    error = script.nonfinite_logits(torch.ones(1, 4), agent)
    assert str(error) == "the policy's logits are not finite (the updates diverged: a weight reached 3e+30)"
