"""Tests of ppo_minatar_lifelong.py: tiny CPU runs of the real script as a subprocess, and its pieces imported."""

import importlib.util
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from run_files import REPO, TINY, cumulative_reward, read_metrics, read_summary, run, start, task_mean_returns, untimed

SCRIPT = "ppo_minatar_lifelong.py"
BATCH = 64  # TINY[SCRIPT]: 2 envs x 32 steps
UPDATES = 6  # 2 tasks x 192 // 64


def load_script():
    sys.path.insert(0, str(REPO))
    spec = importlib.util.spec_from_file_location("ppo_minatar_lifelong", REPO / SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


script = load_script()


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """One tiny run per optimizer, side by side, shared by the tests that only read its outputs."""
    dirs = {optimizer: tmp_path_factory.mktemp(f"tiny_{optimizer}") for optimizer in ("adam", "trac")}
    processes = {o: start(SCRIPT, *TINY[SCRIPT], "--optimizer", o, "--run-dir", d) for o, d in dirs.items()}
    for optimizer, process in processes.items():
        _, stderr = process.communicate(timeout=300)
        assert process.returncode == 0, stderr[-3000:]
    return {optimizer: str(path) for optimizer, path in dirs.items()}


@pytest.mark.parametrize("optimizer", ["adam", "trac"])
def test_tasks_switch_games_and_summary_matches_metrics(tiny_runs, optimizer):
    rows, summary = read_metrics(tiny_runs[optimizer]), read_summary(tiny_runs[optimizer])
    assert [r["update"] for r in rows] == list(range(1, UPDATES + 1))
    assert [r["global_step"] for r in rows] == [BATCH * u for u in range(1, UPDATES + 1)]
    assert [r["task"] for r in rows] == [0, 0, 0, 1, 1, 1]
    assert [r["game"] for r in rows] == ["Breakout"] * 3 + ["SpaceInvaders"] * 3  # the game changes at the boundary
    for row in rows:
        for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "learning_rate"):
            assert math.isfinite(row[key]), (key, row)
        assert 0 < row["entropy"] <= math.log(6) + 1e-6  # MinAtar's six actions in every game
        assert (row["episode_return"] is None) == (row["episodes"] == 0)
        assert (row["scale"] is None) == (optimizer == "adam") and (row["scale_clips"] is None) == (optimizer == "adam")
    # Returns are raw game scores: whole points (one per brick or alien), not normalized rewards.
    score_sums = [r["episode_return"] * r["episodes"] for r in rows if r["episodes"]]
    assert all(abs(s - round(s)) < 1e-9 for s in score_sums) and any(s > 0 for s in score_sums)
    assert summary["script"] == SCRIPT and summary["env_id"] == ["Breakout", "SpaceInvaders"]
    assert summary["optimizer"] == optimizer and summary["completed"] is True and summary["updates"] == UPDATES
    assert summary["num_tasks"] == 2 and summary["steps_per_task"] == 192 and summary["updates_per_task"] == 3
    assert summary["total_timesteps"] == rows[-1]["global_step"]
    assert summary["cumulative_reward"] == pytest.approx(cumulative_reward(rows))
    assert summary["task_mean_return"] == pytest.approx(task_mean_returns(rows, 2))
    assert summary["final_scale"] == rows[-1]["scale"]
    assert summary["args"]["gamma"] == 0.99 and summary["args"]["learning_rate"] == 1e-3


def test_same_seed_gives_same_metrics_and_another_seed_does_not(tiny_runs, tmp_path):
    again, seed2 = tmp_path / "again", tmp_path / "seed2"
    processes = [
        start(SCRIPT, *TINY[SCRIPT], "--optimizer", "adam", "--run-dir", again),
        start(SCRIPT, *TINY[SCRIPT], "--optimizer", "adam", "--seed", "2", "--run-dir", seed2),
    ]
    assert all(process.wait(timeout=300) == 0 for process in processes)
    first = untimed(read_metrics(tiny_runs["adam"]))
    assert untimed(read_metrics(again)) == first and untimed(read_metrics(seed2)) != first


@pytest.mark.parametrize(
    "flags, must_mention",
    [
        (["--games", "Breakout,Pong"], "unknown MinAtar game 'Pong'"),
        (["--games", " , "], "names no game"),
        (["--num-minibatches", "3"], "is not divisible by --num-minibatches 3"),
        (["--steps-per-task", "50"], "--steps-per-task 50 is smaller than one batch"),
        (
            ["--optimizer", "trac", "--learning-rate", "0"],
            "--learning-rate 0 (a frozen initial policy) needs --optimizer adam",
        ),
        (["--sticky-action-prob", "1.5"], "--sticky-action-prob must be in [0, 1]"),
        (["--max-episode-steps", "-1"], "--max-episode-steps must be >= 0"),
    ],
)
def test_bad_input_fails_fast_with_one_line(tmp_path, flags, must_mention):
    run_dir = tmp_path / "run"
    result = run(SCRIPT, *TINY[SCRIPT], *flags, "--run-dir", str(run_dir), timeout=120, expect_rc=2)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and must_mention in lines[0], result.stderr
    assert not run_dir.exists()  # refused before anything was set up


def test_games_are_named_either_way_and_channels_go_to_fixed_slots():
    assert script.resolve_games("SpaceInvaders,space_invaders, breakout") == ("space_invaders",) * 2 + ("breakout",)
    assert script.resolve_games(script.Args.games) == tuple(script.GAME_CHANNELS)  # the five, in MinAtar's order
    assert script.resolve_games("minatar5") == tuple(script.GAME_CHANNELS)  # the same, by a sweep's env name
    # shared: channel c of every game in slot c, 10 slots (Seaquest's 10 channels); disjoint: a block each, 31 slots.
    assert script.input_channels("shared") == 10 and script.input_channels("disjoint") == 4 + 4 + 7 + 10 + 6
    assert script.channel_slots("freeway", "shared") == list(range(7))
    assert script.channel_slots("seaquest", "disjoint") == list(range(15, 25))
    slots = [slot for game in script.GAME_CHANNELS for slot in script.channel_slots(game, "disjoint")]
    assert slots == list(range(31))  # no two games share a slot
    args = script.Args(num_envs=2, games="Seaquest")
    envs = script.make_envs("seaquest", args, task=0)
    for layout in ("shared", "disjoint"):
        frames = script.frames_of(envs, "seaquest", layout)
        assert frames.shape == (2, 10, 10, script.input_channels(layout)) and frames.dtype == torch.uint8
        state = torch.from_numpy(np.stack([env.state() for env in envs]).astype(np.uint8))
        assert torch.equal(frames[..., script.channel_slots("seaquest", layout)], state)
        assert frames.sum() == state.sum() > 0  # nothing outside the game's slots


@pytest.mark.parametrize("network, width", [("minatar", 128), ("impala", 256)])
def test_both_networks_play_every_layout(network, width):
    for layout in ("shared", "disjoint"):
        agent = script.Agent(script.input_channels(layout), network)
        frames = torch.zeros((3, 10, 10, script.input_channels(layout)), dtype=torch.uint8)
        frames[:, 4, 5, 0] = 1
        action, log_prob, entropy, value = agent.get_action_and_value(frames)
        assert action.shape == log_prob.shape == entropy.shape == value.shape == (3,)
        assert agent.actor.in_features == width and agent.actor.out_features == 6
        # The heads start small (orthogonal, gain 0.01): the initial policy is near uniform.
        assert torch.allclose(entropy, torch.full((3,), math.log(6)), atol=1e-3)
    if network == "impala":  # 10x10 pooled to 5, 3 and 2: the fully connected layer takes 32 x 2 x 2
        assert agent.network[5].in_features == 32 * 2 * 2


def test_a_games_state_survives_the_checkpoint_format():
    """A game saved mid-episode into weights_only types, loaded into a fresh env, plays on exactly as the original."""
    args = script.Args(num_envs=1)
    for game in script.GAME_CHANNELS:
        original = script.make_envs(game, args, task=0)[0]
        for step in range(60):
            if original.act(step % 6)[1]:
                original.reset()
        path = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"minatar_game_{os.getpid()}.pt")
        torch.save(script.saved_game(original), path)
        copy = script.make_envs(game, script.Args(num_envs=1, seed=99), task=3)[0]  # another seed's game
        script.load_game(copy, torch.load(path, weights_only=True))
        os.remove(path)
        for step in range(300):
            action = (step * 7) % 6
            assert original.act(action) == copy.act(action), (game, step)
            assert np.array_equal(original.state(), copy.state()), (game, step)


def test_hard_kill_then_resume_mid_task_is_bit_for_bit(tmp_path):
    # Tasks of 5 updates, a checkpoint every 3: killed after its 4th row, the run resumes from update 3, inside
    # task 0, with the games' saved state, and gives the rows of an uninterrupted run.
    flags = [*TINY[SCRIPT], "--steps-per-task", "320", "--optimizer", "trac"]
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    uninterrupted = start(SCRIPT, *flags, "--checkpoint-every", "0", "--run-dir", reference, stdout=subprocess.DEVNULL)
    process = start(SCRIPT, *flags, "--checkpoint-every", "3", "--run-dir", killed, stdout=subprocess.DEVNULL)
    metrics = killed / "metrics.jsonl"
    while process.poll() is None and (not metrics.exists() or metrics.read_bytes().count(b"\n") < 4):
        time.sleep(0.01)
    process.kill()
    process.wait(timeout=60)
    assert torch.load(killed / "checkpoint.pt", weights_only=True)["update"] == 3
    assert 4 <= metrics.read_bytes().count(b"\n") < 10  # the rows past the checkpoint are redone
    assert uninterrupted.wait(timeout=300) == 0
    run(SCRIPT, "--resume", killed)
    rows = untimed(read_metrics(killed))
    assert len(rows) == 10 and rows == untimed(read_metrics(reference)) and read_summary(killed)["completed"] is True


def test_frozen_policy_never_moves_and_warm_start_switches_to_trac(tmp_path):
    frozen, warm = tmp_path / "frozen", tmp_path / "warm"
    processes = [
        start(
            SCRIPT,
            *TINY[SCRIPT],
            "--optimizer",
            "adam",
            "--learning-rate",
            "0",
            "--checkpoint-every",
            "1",
            "--run-dir",
            frozen,
        ),  # fmt: skip
        start(SCRIPT, *TINY[SCRIPT], "--optimizer", "trac", "--warmstart-steps", str(2 * BATCH), "--run-dir", warm),
    ]
    assert all(process.wait(timeout=300) == 0 for process in processes)
    torch.manual_seed(1)  # the run's seed: its first draws are the network's initial weights
    initial = script.Agent(10, "minatar").state_dict()
    final = torch.load(frozen / "checkpoint.pt", weights_only=True)["agent"]
    assert all(torch.equal(initial[name], final[name]) for name in initial)
    scales = [row["scale"] for row in read_metrics(warm)]
    assert scales[:2] == [None, None] and all(isinstance(s, float) for s in scales[2:])
