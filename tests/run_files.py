"""What the tests share: the environment the scripts run in, waiting for them, readers for a run dir's outputs, and
the metric as experiments/aggregate.py computes it (its own tests check it by hand)."""

import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "experiments"))
from aggregate import cumulative_reward, task_mean_returns  # noqa: E402, F401  (for the script tests)
from sweep import read_summary  # noqa: E402, F401  (the one reader of summary.json)

# For the scripts run as subprocesses: one torch thread (on a loaded 2-core machine OpenMP's spinning
# threads can turn seconds into minutes), and W&B offline, so that --track runs without a login.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline", "WANDB_SILENT": "true"}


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


# The fields of a metrics row that measure time: they differ between two runs of the same seed.
TIMING_FIELDS = ("sps", "env_time_s", "inference_time_s", "update_time_s")


def untimed(rows):
    return [{k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in rows]
