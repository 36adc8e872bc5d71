"""Tests that the PPO update of each script is right, not only that it runs: they fail when the
policy is pushed away from its advantages (a flipped policy loss, negated advantages, an inverted
ratio), which the tests of files, flags and determinism cannot see.

- Control: a short CartPole run must rise well above a random policy's return.
- Procgen and Atari (too slow to learn on a CPU in seconds): the first PPO step of a tiny run is
  checked from inside the real script, against the policy gradient computed here.
"""

import json
import subprocess
import sys

import pytest

from run_files import ENV, REPO, run

# Episode mode: every update plays one episode in each of 2 envs, cut at 100 steps. Measured over
# 30 updates (deterministic for a seed on CPU), the best 5-update mean return is 78.6 to 100 over
# seeds 1-8 (100 at seed 1); when nothing is learned (--learning-rate 1e-9; 23.5 per episode on
# average) it is 28 to 40 at seeds 1-3, and about 10 with the policy loss's sign flipped.
CARTPOLE_UPDATES = 30
CARTPOLE = "--env-id CartPole-v1 --optimizer adam --num-tasks 1 --max-episode-steps 100 --checkpoint-every 0".split()
CARTPOLE += ["--updates-per-task", str(CARTPOLE_UPDATES), "--seed", "1", "--no-cuda"]
WINDOW = 5  # updates, i.e. 10 episodes
LEARNED_RETURN = 60.0


def test_cartpole_return_rises_well_above_a_random_policy(tmp_path):
    run_dir = tmp_path / "cartpole"
    run("ppo_control_lifelong.py", *CARTPOLE, "--run-dir", run_dir, cwd=tmp_path)
    with open(run_dir / "metrics.jsonl") as f:
        returns = [json.loads(line)["episode_return"] for line in f]
    assert len(returns) == CARTPOLE_UPDATES and None not in returns  # every update ends its episodes
    # The best window, not the last: Adam at lr 0.01 can collapse after it has learned.
    best = max(sum(returns[i : i + WINDOW]) / WINDOW for i in range(len(returns) - WINDOW + 1))
    assert best > LEARNED_RETURN, f"best {WINDOW}-update mean return {best:.1f}; returns {returns}"


# Runs a script as __main__ with hooks on every optimizer step. Before the first step it reads the
# loop's variables (CleanRL's names) from the script's frame and records: the cosine between the
# actor head's gradient (the head gets no value-loss gradient, and --ent-coef 0 leaves it the
# policy loss's alone) and the gradient of -mean(A log pi(a|s)), PPO's at ratio 1; the log ratio,
# which is 0 at the first step up to rounding; and the correlation of b_advantages with GAE
# recomputed here from the rollout buffers. After that step: mean(A * change of log pi(a|s)) over
# the minibatch from the actor head's step (on the features before the step), > 0 when the step
# moved the policy towards the actions of positive advantage. The head's alone, since the trunk also
# follows the value loss; at Adam's lr 1e-3 this change matched its first-order prediction (head step
# . gradient) within 1% on 5 Atari seeds, so its sign is the step's direction, not rounding.
HARNESS = r"""
import json, os, runpy, sys
import torch
from torch.optim.optimizer import register_optimizer_step_post_hook, register_optimizer_step_pre_hook

script, report_path, *flags = sys.argv[1:]
first_step = {}


def loop_variables():
    frame = sys._getframe(1)
    while frame is not None and "b_advantages" not in frame.f_locals:
        frame = frame.f_back
    if frame is None:
        raise RuntimeError("no frame of the script holds b_advantages: were CleanRL's names changed?")
    return frame.f_locals


def gae_from_buffers(v):
    gamma, gae_lambda = v["args"].gamma, v["args"].gae_lambda
    values = v["values_buf"]
    next_values = torch.cat([values[1:], v["next_value"][None]])
    next_nonterminal = 1.0 - torch.cat([v["dones_buf"][1:], v["next_done"][None]])
    deltas = v["rewards_buf"] + gamma * next_values * next_nonterminal - values
    advantages, later = torch.zeros_like(deltas), torch.zeros_like(deltas[0])
    for t in reversed(range(len(deltas))):
        later = deltas[t] + gamma * gae_lambda * next_nonterminal[t] * later
        advantages[t] = later
    return advantages.reshape(-1)


def before_step(optimizer, args, kwargs):
    if first_step:
        return
    v = loop_variables()
    agent, mb = v["agent"], v["mb"]
    obs, actions, advantages = v["b_obs"][mb], v["b_actions"][mb], v["b_advantages"][mb]
    head = [agent.actor.weight, agent.actor.bias]
    def keep_head_input(module, inputs):
        first_step["hidden"] = inputs[0].detach()

    head_input = agent.actor.register_forward_pre_hook(keep_head_input)
    with torch.enable_grad():
        logprob = agent.get_action_and_value(obs, actions)[1]
        expected = torch.autograd.grad(-(advantages * logprob).mean(), head)
    head_input.remove()
    expected = torch.cat([g.flatten() for g in expected])
    actual = torch.cat([p.grad.flatten() for p in head])
    first_step.update(optimizer=optimizer, actions=actions, advantages=advantages, logprob=logprob.detach())
    first_step["report"] = {
        "gradient_cosine": float(torch.nn.functional.cosine_similarity(actual, expected, dim=0)),
        "max_abs_log_ratio": float((logprob.detach() - v["b_logprobs"][mb]).abs().max()),
        "advantage_correlation": float(torch.corrcoef(torch.stack([v["b_advantages"], gae_from_buffers(v)]))[0, 1]),
    }


def after_step(optimizer, args, kwargs):
    if first_step.get("optimizer") is not optimizer or "head_advantage_weighted_change" in first_step["report"]:
        return
    actor = loop_variables()["agent"].actor
    with torch.no_grad():
        logprob = torch.log_softmax(actor(first_step["hidden"]), 1).gather(1, first_step["actions"][:, None])[:, 0]
    change = (first_step["advantages"] * (logprob - first_step["logprob"])).mean()
    first_step["report"]["head_advantage_weighted_change"] = float(change)
    with open(report_path, "w") as f:
        json.dump(first_step["report"], f)


register_optimizer_step_pre_hook(before_step)
register_optimizer_step_post_hook(after_step)
sys.path.insert(0, os.path.dirname(script))
sys.argv = [script, *flags]
runpy.run_path(script, run_name="__main__")
"""

# One update of the tiny sizes of tests/test_ppo_procgen_lifelong.py and tests/test_ppo_atari_lifelong.py.
# Adam: TRAC's first step leaves the weights where they are (its scale starts at 0).
ONE_STEP = [
    "--num-envs",
    "2",
    "--num-steps",
    "32",
    "--num-minibatches",
    "2",
    "--update-epochs",
    "1",
    "--steps-per-task",
    "64",
    "--num-tasks",
    "1",
    "--optimizer",
    "adam",
    "--ent-coef",
    "0",
    "--checkpoint-every",
    "0",
    "--no-cuda",
]
VISION = {
    "ppo_procgen_lifelong.py": ["--env-id", "chaser"],
    "ppo_atari_lifelong.py": ["--games", "UpNDown,Galaxian", "--max-episode-frames", "128", "--preprocessing", "deepmind"],
}


@pytest.mark.parametrize("script", sorted(VISION))
def test_first_step_follows_the_policy_gradient_of_the_advantages(script, tmp_path):
    report_path = tmp_path / "first_step.json"
    command = [
        sys.executable,
        "-c",
        HARNESS,
        str(REPO / script),
        str(report_path),
        *VISION[script],
        *ONE_STEP,
        "--run-dir",
        str(tmp_path / "run"),
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=ENV, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(report_path.read_text())
    assert report["max_abs_log_ratio"] < 1e-4, report  # the first step: ratio 1, so no clipping
    assert report["advantage_correlation"] > 0.999, report  # b_advantages is GAE, normalized
    assert report["gradient_cosine"] > 0.99, report
    assert report["head_advantage_weighted_change"] > 0, report
