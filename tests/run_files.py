"""What the tests share: each script's tiny run, the one way to start a script, waiting for it, readers for a run
dir's outputs, and the metric as experiments/aggregate.py computes it (its own tests check it by hand)."""

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "experiments"))
from aggregate import cumulative_reward, task_mean_returns  # noqa: E402, F401  (for the script tests)
from reference_runs import untimed  # noqa: E402, F401  (metrics rows without their timing fields)
from sweep import read_summary  # noqa: E402, F401  (the one reader of summary.json)

# For the scripts run as subprocesses: one torch thread (on a loaded 2-core machine OpenMP's spinning
# threads can turn seconds into minutes), and W&B offline, so that --track runs without a login.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline", "WANDB_SILENT": "true"}


SCRIPTS = ("ppo_control_lifelong.py", "ppo_procgen_lifelong.py", "ppo_atari_lifelong.py", "ppo_minatar_lifelong.py")
# Each script's tiny run on the CPU: 2 tasks of 3 updates, 2 envs, episodes short enough to end in every rollout.
# Every script test starts from these flags; tyro keeps a flag's last value, so a test names only what it changes
# after them (`*TINY[script], "--num-tasks", "3"`).
TINY = {
    "ppo_control_lifelong.py": "--env-id CartPole-v1 --num-tasks 2 --updates-per-task 3 --max-episode-steps 50 "
    "--no-cuda".split(),
    # chaser ends episodes every few dozen steps under a near-random policy, so tiny runs see returns.
    "ppo_procgen_lifelong.py": "--env-id chaser --num-envs 2 --num-steps 32 --num-minibatches 2 --steps-per-task 192 "
    "--num-tasks 2 --no-cuda".split(),
    # Two 6-action games that score within a few steps of random play (in multiples of 10 points), 128-frame (32-step)
    # episodes that end inside every 32-step rollout, and 84x84 frames, fast on a CPU.
    "ppo_atari_lifelong.py": "--games UpNDown,Galaxian --num-tasks 2 --num-envs 2 --num-steps 32 --num-minibatches 2 "
    "--update-epochs 1 --steps-per-task 192 --max-episode-frames 128 --preprocessing deepmind --no-cuda".split(),
    # Two games whose random play scores within a few dozen steps (a brick, an alien).
    "ppo_minatar_lifelong.py": "--games Breakout,SpaceInvaders --num-tasks 2 --num-envs 2 --num-steps 32 --num-minibatches 2 "
    "--steps-per-task 192 --no-cuda".split(),
}
TINY_UPDATES = 6


def command(script, *flags):
    """The command line of a script (a name in SCRIPTS) run with these flags by this Python."""
    return [sys.executable, str(REPO / script), *map(str, flags)]


def start(script, *flags, cwd=REPO, env=ENV, **popen):
    """A script started as a subprocess, its output piped as text unless `popen` says otherwise; finish() waits for it."""
    popen = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, **popen}
    return subprocess.Popen(command(script, *flags), cwd=cwd, env=env, text=True, **popen)


def run(script, *flags, expect_rc=0, cwd=REPO, env=ENV, timeout=600):
    """A script run to its end: the CompletedProcess, once its exit code is checked (stderr's end shown if not)."""
    result = subprocess.run(command(script, *flags), cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == expect_rc, result.stderr[-3000:]
    return result


def finish(process, timeout=300):
    """Wait for a script started with stdout and stderr piped: (exit code, stdout, stderr)."""
    stdout, stderr = process.communicate(timeout=timeout)
    return process.returncode, stdout, stderr


def read_metrics(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def wandb_run_ids(run_dir):
    """The W&B run of each session of a --track run in W&B's offline mode, in order, from
    <run dir>/wandb/offline-run-<time>-<id>."""
    names = sorted(os.listdir(os.path.join(run_dir, "wandb")))
    return [name.rsplit("-", 1)[1] for name in names if name.startswith("offline-run-")]
