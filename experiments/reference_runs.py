"""Tiny runs of every mode of the four scripts, to check that a change for readers moves no number.

    python experiments/reference_runs.py --out /tmp/before        # at the previous commit
    python experiments/reference_runs.py --out /tmp/after         # at the new one
    python experiments/reference_runs.py --compare /tmp/before /tmp/after

--compare prints one line per run (SAME, or the first row and field that differ) and exits 1 if any differs. A field
that only the new runs have (a new diagnostic) is named after SAME, not counted as a difference.
Timing fields (sps and the per-phase seconds) are left out: they differ between two runs of one seed.
"""

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

from sweep import fail

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMING_FIELDS = ("sps", "env_time_s", "inference_time_s", "update_time_s", "diagnostics_time_s")
CONTROL = "ppo_control_lifelong.py --env-id CartPole-v1 --num-tasks 2 --updates-per-task 5 --max-episode-steps 50".split()
PROCGEN = (
    "ppo_procgen_lifelong.py --env-id chaser --num-envs 2 --num-steps 16 --num-minibatches 2 --steps-per-task 96 --num-tasks 2"
).split()
ATARI = (
    "ppo_atari_lifelong.py --games UpNDown,Galaxian --num-tasks 2 --num-envs 2 --num-steps 16 --num-minibatches 2 "
    "--update-epochs 1 --steps-per-task 96 --max-episode-frames 64"
).split()
MINATAR = (
    "ppo_minatar_lifelong.py --games Breakout,SpaceInvaders --num-tasks 2 --num-envs 2 --num-steps 16 --num-minibatches 2 "
    "--steps-per-task 96"
).split()
RUNS = {
    "control-adam": CONTROL + ["--optimizer", "adam"],
    "control-trac": CONTROL + ["--optimizer", "trac"],
    "control-trac-official": CONTROL + ["--optimizer", "trac-official"],
    "control-mechanic": CONTROL + ["--optimizer", "mechanic"],
    "control-frozen": CONTROL + ["--optimizer", "adam", "--learning-rate", "0"],
    "control-trac-flags": CONTROL + ["--optimizer", "trac", "--trac-betas", "0.9,0.99", "--trac-eps", "1e-4"],
    "control-layernorm-l2": CONTROL + ["--layer-norm", "--l2-init-coef", "0.01", "--activation", "crelu"],
    "control-warmstart": CONTROL + ["--optimizer", "trac", "--warmstart-updates", "3"],
    "procgen-adam": PROCGEN + ["--optimizer", "adam"],
    "procgen-trac": PROCGEN + ["--optimizer", "trac"],
    "atari-adam": ATARI + ["--optimizer", "adam"],
    "atari-trac": ATARI + ["--optimizer", "trac"],
    "minatar-adam": MINATAR + ["--optimizer", "adam"],
    "minatar-trac": MINATAR + ["--optimizer", "trac"],
}


def run(name: str, out: str) -> str:
    script, *flags = RUNS[name]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, os.path.join(REPO, script), *flags, "--no-cuda", "--run-dir", os.path.join(out, name)]
    result = subprocess.run(command, env=env, capture_output=True, text=True)
    return f"{name}: {'ok' if result.returncode == 0 else 'FAILED ' + result.stderr.strip()[-500:]}"


def untimed(rows: list) -> list:
    """Metrics rows without the fields that measure time (they differ between two runs of one seed)."""
    return [{k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in rows]


def untimed_rows(run_dir: str) -> list:
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return untimed([json.loads(line) for line in f])


def compare(before: str, after: str) -> bool:
    """Every field of BEFORE's rows must be in AFTER's with the same value; fields only AFTER has are new ones, named."""
    same = True
    for name in RUNS:
        a, b = untimed_rows(os.path.join(before, name)), untimed_rows(os.path.join(after, name))
        diff = next(((i, k) for i, (x, y) in enumerate(zip(a, b)) for k in x if k not in y or x[k] != y[k]), None)
        added = sorted({k for y in b for k in y} - {k for x in a for k in x})
        if len(a) != len(b) or diff:
            same = False
            print(f"{name}: DIFFERENT ({len(a)} vs {len(b)} rows; first difference: row, field {diff})")
        else:
            print(f"{name}: SAME ({len(a)} rows{'; new fields: ' + ', '.join(added) if added else ''})")
    return same


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", help="a new dir for the runs")
    parser.add_argument("--compare", nargs=2, metavar=("BEFORE", "AFTER"))
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    if args.compare:
        for folder in args.compare:  # both sets whole, before a line is printed
            missing = [name for name in RUNS if not os.path.isfile(os.path.join(folder, name, "metrics.jsonl"))]
            if missing:
                fail(f"--compare: {folder} lacks {missing[0]}/metrics.jsonl (make it with --out {folder})")
        sys.exit(0 if compare(*args.compare) else 1)
    if not args.out or os.path.lexists(args.out):
        fail("--out must name a dir that does not exist yet")
    try:
        os.makedirs(args.out)
    except OSError as error:
        fail(f"--out {args.out}: cannot make it ({error.strerror or error})")
    with ThreadPoolExecutor(args.workers) as pool:
        for line in pool.map(lambda name: run(name, args.out), RUNS):
            print(line, flush=True)
