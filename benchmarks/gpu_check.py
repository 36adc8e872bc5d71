"""Check TRAC and the vision scripts on one CUDA device in a few minutes, and print the README's figures.

    python benchmarks/gpu_check.py            # on a machine with a GPU: at most 8 minutes
    python benchmarks/gpu_check.py --quick    # tiny sizes on the CPU, as CI runs it (so it cannot rot)

1. tests/test_trac.py on the device (the tests that build their parameters through its helpers).
2. benchmarks/bench_trac_step.py on the IMPALA CNN and a 25M-parameter MLP: one TRAC step against
   Adam (default, foreach, fused) and the reference package, median over fresh processes.
3. ppo_procgen_lifelong.py and ppo_atari_lifelong.py for a few updates with adam and with trac at the
   paper's batch sizes (1000 and 2000 steps per update): steps per second, peak GPU memory, the
   share of time in env stepping, rollout inference and the update, and the plasticity diagnostics'
   time as a share of the update's.
4. One markdown block for the README. The exit code is non-zero if any part failed.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Each vision script at the paper's batch (the scripts' defaults), one task of 6 updates; the first
# update (cuDNN autotuning, allocations) is left out of the figures.
SCRIPT_RUNS = {
    "ppo_procgen_lifelong.py": ["--env-id", "starpilot", "--num-tasks", "1", "--steps-per-task", "6000"],
    "ppo_atari_lifelong.py": ["--games", "atari6", "--num-tasks", "1", "--steps-per-task", "12000"],
}
QUICK_SCRIPT_RUNS = {
    "ppo_procgen_lifelong.py": "--env-id chaser --num-tasks 1 --num-envs 2 --num-steps 16 --num-minibatches 2 "
    "--steps-per-task 64".split(),
    "ppo_atari_lifelong.py": "--games Qbert --num-tasks 1 --num-envs 2 --num-steps 16 --num-minibatches 2 --update-epochs 1 "
    "--steps-per-task 64 --preprocessing deepmind".split(),
}


def run(command, timeout, env=None):
    """(exit code, output); a command past its timeout counts as failed."""
    try:
        done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        return done.returncode, done.stdout + done.stderr
    except subprocess.TimeoutExpired as expired:
        return 124, f"timed out after {timeout} s\n{expired.stdout or ''}{expired.stderr or ''}"


def check_trac_tests(device, quick, timeout):
    subset = ["-k", "noisy_quadratic or nonfinite_first or several_dtypes"] if quick else []  # CI runs them all anyway
    code, output = run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_trac.py", *subset],
        timeout,
        env={**os.environ, "TRAC_TEST_DEVICE": device},
    )
    summary = re.findall(r"^=*\s*(\d+ passed.*?)\s*=*$", output, re.M)
    return code == 0, f"`tests/test_trac.py` on {device}: " + (summary[-1] if summary else output.strip()[-300:])


def check_step_speed(device, quick, timeout):
    flags = (
        ["--models", "control", "--processes", "1", "--steps", "2", "--rounds", "1"]
        if quick
        else ["--models", "IMPALA CNN,MLP 25M", "--processes", "3", "--steps", "30", "--rounds", "10"]
    )
    code, output = run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "bench_trac_step.py"), "--device", device, *flags], timeout
    )
    table = [line for line in output.splitlines() if line.startswith("|")]
    return code == 0 and len(table) >= 3, "\n".join(table) if table else output.strip()[-600:]


def check_script(script, optimizer, device, quick, out_dir, timeout):
    """One short run: its row of the table, or why it failed."""
    run_dir = os.path.join(out_dir, f"{script[:-3]}-{optimizer}")
    flags = (QUICK_SCRIPT_RUNS if quick else SCRIPT_RUNS)[script]
    device_flag = "--cuda" if device == "cuda" else "--no-cuda"
    code, output = run(
        [
            sys.executable,
            os.path.join(ROOT, script),
            *flags,
            "--optimizer",
            optimizer,
            device_flag,
            "--checkpoint-every",
            "0",
            "--run-dir",
            run_dir,
        ],
        timeout,
        env={**os.environ, "WANDB_MODE": "disabled"},
    )
    try:
        with open(os.path.join(run_dir, "metrics.jsonl")) as f:
            rows = [json.loads(line) for line in f]
    except OSError:
        rows = []
    if code != 0 or not rows:
        return False, f"| {script} | {optimizer} | failed (exit {code}): {output.strip().splitlines()[-1:]} | | | | | |"
    timed = rows[1:] or rows
    env, inference, update = (sum(row[key] for row in timed) for key in ("env_time_s", "inference_time_s", "update_time_s"))
    total = env + inference + update
    steps = rows[-1]["global_step"] - (rows[0]["global_step"] if len(rows) > 1 else 0)
    memory = rows[-1].get("peak_gpu_memory_mib")
    memory_text = f"{memory / 1024:.2f} GiB" if memory is not None else "-"
    batch = rows[0]["global_step"]
    diagnostics = sum(row["diagnostics_time_s"] for row in timed)  # computed after each update, outside its time
    return True, (
        f"| {script} | {optimizer} | {batch} | {steps / total:,.0f} | {memory_text} | {100 * env / total:.0f}% | "
        f"{100 * inference / total:.0f}% | {100 * update / total:.0f}% | {100 * diagnostics / update:.1f}% |"
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes on the CPU (what CI runs)")
    parser.add_argument("--out", default=None, help="where the runs go (default: a temporary dir)")
    args = parser.parse_args()
    device = "cpu" if args.quick else "cuda"
    if device == "cuda" and not torch.cuda.is_available():
        parser.error("torch sees no CUDA device; use --quick to check the CPU path")
    started = time.time()
    name = torch.cuda.get_device_name(0) if device == "cuda" else "CPU (--quick: tiny sizes, not figures)"
    limits = (120, 240, 120) if args.quick else (100, 140, 55)  # tests, step speed, one script run (seconds)
    results = []
    with tempfile.TemporaryDirectory() as scratch:
        out_dir = args.out or scratch
        results.append(check_trac_tests(device, args.quick, limits[0]))
        print(results[-1][1], flush=True)
        results.append(check_step_speed(device, args.quick, limits[1]))
        print(results[-1][1], flush=True)
        rows = []
        for script in SCRIPT_RUNS:
            for optimizer in ("adam", "trac"):
                results.append(check_script(script, optimizer, device, args.quick, out_dir, limits[2]))
                rows.append(results[-1][1])
                print(rows[-1], flush=True)
    ok = all(passed for passed, _ in results)
    print(
        f"\n### GPU check: {name}, torch {torch.__version__}, {time.strftime('%Y-%m-%d')}, "
        f"`python benchmarks/gpu_check.py{' --quick' if args.quick else ''}` ({time.time() - started:.0f} s)\n"
    )
    print(results[0][1] + "\n")
    print("One optimizer step, ms (median [range] over fresh processes):\n")
    print(results[1][1] + "\n")
    print("The vision scripts for a few updates at the paper's batch (the first update left out):\n")
    print(
        "| script | optimizer | steps per update | steps/s | peak GPU memory | env | inference | update | "
        "diagnostics / update |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    if not ok:
        print("\nFAILED: " + "; ".join(text.splitlines()[0] for passed, text in results if not passed), file=sys.stderr)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
