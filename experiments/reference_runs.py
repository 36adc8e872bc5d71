"""Tiny runs of every mode of the four scripts, to check that a change for readers moves no number.

    python experiments/reference_runs.py --out /tmp/before        # at the previous commit
    python experiments/reference_runs.py --out /tmp/after         # at the new one
    python experiments/reference_runs.py --compare /tmp/before /tmp/after

    python experiments/reference_runs.py --compare-grids results/control runs/control-diagnostics

--compare prints one line per run (SAME, or the first row and field that differ) and exits 1 if any differs. A field
that only the new runs have (a new diagnostic) is named after SAME, not counted as a difference. --compare-grids does
the same for two sweep roots (metrics.jsonl or .gz): every completed run of the second against the first's run of its
env, method and seed, so that a rerun of committed runs with new code shows whether it reproduces them.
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


def first_difference(a: list, b: list):
    """(row, field) of the first field of the rows `a` that `b`'s rows lack or hold with another value, or None."""
    return next(((i, k) for i, (x, y) in enumerate(zip(a, b)) for k in x if k not in y or x[k] != y[k]), None)


def reproduces(a: list, b: list) -> bool:
    """Whether the rows `b` hold every field of the rows `a` with the same value, timing fields aside (`b` may add some)."""
    a, b = untimed(a), untimed(b)
    return len(a) == len(b) and first_difference(a, b) is None


def compare_rows(name: str, a: list, b: list) -> bool:
    """Every field of the rows `a` must be in `b`'s with the same value; fields only `b` has are new ones, named."""
    diff = first_difference(a, b)
    added = sorted({k for y in b for k in y} - {k for x in a for k in x})
    if len(a) != len(b) or diff:
        print(f"{name}: DIFFERENT ({len(a)} vs {len(b)} rows; first difference: row, field {diff})")
        return False
    print(f"{name}: SAME ({len(a)} rows{'; new fields: ' + ', '.join(added) if added else ''})")
    return True


def compare(before: str, after: str) -> bool:
    results = [
        compare_rows(name, untimed_rows(os.path.join(before, name)), untimed_rows(os.path.join(after, name))) for name in RUNS
    ]
    return all(results)


def compare_grids(old_root: str, new_root: str) -> bool:
    """Each completed run under new_root against old_root's run of the same env, method and seed."""
    from aggregate import load_runs

    old = {(run.env, run.method, run.seed): run for run in load_runs([old_root])}
    new = load_runs([new_root])
    if not new:
        fail(f"--compare-grids: {new_root} holds no completed run")
    results = []
    for run in new:
        name = f"{run.env}/{run.method}/seed{run.seed}"
        if (run.env, run.method, run.seed) not in old:
            print(f"{name}: MISSING from {old_root}")
            results.append(False)
            continue
        results.append(compare_rows(name, untimed(old[run.env, run.method, run.seed].rows), untimed(run.rows)))
    return all(results)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", help="a new dir for the runs")
    parser.add_argument("--compare", nargs=2, metavar=("BEFORE", "AFTER"))
    parser.add_argument("--compare-grids", nargs=2, metavar=("OLD_ROOT", "NEW_ROOT"))
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    if args.compare_grids:
        sys.exit(0 if compare_grids(*args.compare_grids) else 1)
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
