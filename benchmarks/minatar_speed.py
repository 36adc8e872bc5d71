"""Speed of ppo_minatar_lifelong.py on this CPU: adam and trac, with each network, at the script's batch sizes.

    python benchmarks/minatar_speed.py                  # about 4 minutes; run it on an otherwise idle machine
    python benchmarks/minatar_speed.py --steps 4000     # a quick look

Each configuration is one task of --steps env steps of --game in a fresh process with one torch thread, one at a
time. It prints a markdown table: steps/s (the last row's `sps`, which counts from the first update on, so start-up is
left out) and the median seconds per update in env stepping, rollout inference and the update, as the rows log them.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS = [(network, optimizer) for network in ("minatar", "impala") for optimizer in ("adam", "trac")]


def measure(network: str, optimizer: str, args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = os.path.join(tmp, "run")
        flags = ["--games", args.game, "--num-tasks", "1", "--steps-per-task", str(args.steps), "--seed", "1"]
        flags += ["--network", network, "--optimizer", optimizer, "--no-cuda", "--run-dir", run_dir]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        script = os.path.join(ROOT, "ppo_minatar_lifelong.py")
        result = subprocess.run([sys.executable, script, *flags], env=env, capture_output=True, text=True)
        if result.returncode != 0:
            sys.exit(f"error: {network} {optimizer} failed: {result.stderr.strip()[-500:]}")
        with open(os.path.join(run_dir, "metrics.jsonl")) as f:
            rows = [json.loads(line) for line in f][1:]  # the first update holds the start-up
    median = {key: statistics.median(row[key] for row in rows) for key in ("env_time_s", "inference_time_s", "update_time_s")}
    return {"sps": rows[-1]["sps"], **median, "updates": len(rows) + 1}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=40000, help="env steps per configuration (2000 per update)")
    parser.add_argument("--game", default="Breakout", help="the one game played")
    args = parser.parse_args()
    if args.steps < 4000:
        parser.error("--steps must be at least 4000 (two updates: the first is left out)")
    print("| network | optimizer | steps/s | env s/update | inference s/update | update s/update | updates |")
    print("|---|---|---|---|---|---|---|")
    for network, optimizer in CONFIGS:
        m = measure(network, optimizer, args)
        print(
            f"| {network} | {optimizer} | {m['sps']} | {m['env_time_s']:.3f} | {m['inference_time_s']:.3f} | "
            f"{m['update_time_s']:.3f} | {m['updates']} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
