"""benchmarks/: bench_trac_step.py end to end at a few steps (its fresh processes and its table), and
gpu_check.py's CPU mode, which CI runs so that the GPU check cannot rot."""

import os
import re
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "benchmarks", "bench_trac_step.py")
SPREAD = re.compile(r"^(\d+\.\d+)x? \[(\d+\.\d+)-(\d+\.\d+)\]$")


def run_bench(*flags):
    return subprocess.run([sys.executable, BENCH, *flags], capture_output=True, text=True, timeout=300)


def test_step_benchmark_gives_median_and_range_over_fresh_processes():
    done = run_bench("--processes", "2", "--steps", "2", "--rounds", "1")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert sum(line.startswith("process ") for line in lines) == 2
    table = [line.strip("| ").split(" | ") for line in lines if line.startswith("| ") and "params" not in line]
    rows = {cells[0]: cells for cells in table}
    assert set(rows) == {"control", "MLP", "IMPALA CNN"}
    for name, cells in rows.items():
        assert len(cells) == 13, cells
        # Adam, TRAC(Adam), TRAC / Adam, then the same for foreach and fused: each a median inside its range.
        for cell in cells[2:11]:
            median, low, high = map(float, SPREAD.match(cell.strip()).groups())
            assert 0 < low <= median <= high
    assert rows["MLP"][1] == "216,586" and rows["control"][1] == "68,997"


def test_step_benchmark_rejects_a_non_positive_count_before_timing():
    done = run_bench("--processes", "0")
    assert done.returncode == 2
    assert "--processes must be at least 1" in done.stderr
    assert "process 1" not in done.stdout


def test_gpu_check_runs_end_to_end_on_the_cpu_with_quick():
    done = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "gpu_check.py"), "--quick"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    block = done.stdout[done.stdout.index("### GPU check: CPU") :]
    assert re.search(r"`tests/test_trac.py` on cpu: \d+ passed", block)
    assert re.search(r"^\| control \| 68,997 \| \d+\.\d+ \|", block, re.M)
    rows = re.findall(
        r"^\| (ppo_\w+\.py) \| (adam|trac) \| 32 \| ([\d,]+) \| - \| (\d+)% \| (\d+)% \| (\d+)% \|$", block, re.M
    )
    assert [(script, optimizer) for script, optimizer, *_ in rows] == [
        ("ppo_procgen_lifelong.py", "adam"),
        ("ppo_procgen_lifelong.py", "trac"),
        ("ppo_atari_lifelong.py", "adam"),
        ("ppo_atari_lifelong.py", "trac"),
    ]
    for *_, sps, env, inference, update in rows:
        assert int(sps.replace(",", "")) > 0 and 97 <= int(env) + int(inference) + int(update) <= 103


@pytest.mark.skipif(torch.cuda.is_available(), reason="the message for machines without a GPU; a GPU runs the full check")
def test_gpu_check_refuses_without_a_gpu():
    done = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "gpu_check.py")], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2 and "torch sees no CUDA device; use --quick" in done.stderr
