"""benchmarks/: bench_trac_step.py end to end at a few steps (its fresh processes and its table),
gpu_check.py's CPU mode, which CI runs so that the GPU check cannot rot, and trac_implementations.py at tiny sizes."""

import json
import os
import re
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "benchmarks", "bench_trac_step.py")
IMPLEMENTATIONS = os.path.join(ROOT, "benchmarks", "trac_implementations.py")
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
        r"^\| (ppo_\w+\.py) \| (adam|trac) \| 32 \| ([\d,]+) \| - \| (\d+)% \| (\d+)% \| (\d+)% \| (\d+\.\d)% \|$",
        block,
        re.M,
    )
    assert [(script, optimizer) for script, optimizer, *_ in rows] == [
        ("ppo_procgen_lifelong.py", "adam"),
        ("ppo_procgen_lifelong.py", "trac"),
        ("ppo_atari_lifelong.py", "adam"),
        ("ppo_atari_lifelong.py", "trac"),
    ]
    for *_, sps, env, inference, update, diagnostics in rows:
        assert int(sps.replace(",", "")) > 0 and 97 <= int(env) + int(inference) + int(update) <= 103
        assert float(diagnostics) > 0  # (at these tiny sizes it can rival the update's time: Atari's 32-frame update)


@pytest.mark.skipif(torch.cuda.is_available(), reason="the message for machines without a GPU; a GPU runs the full check")
def test_gpu_check_refuses_without_a_gpu():
    done = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "gpu_check.py")], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2 and "torch sees no CUDA device; use --quick" in done.stderr


def test_trac_implementations_compares_ours_with_the_authors_package(tmp_path):
    """pytorch-optimizer is hidden (CI installs requirements.txt, which lacks it), so the test is the same everywhere."""
    hide = "import runpy, sys; sys.modules['pytorch_optimizer'] = None; sys.argv = sys.argv[1:]; "
    hide += "runpy.run_path(sys.argv[0], run_name='__main__')"
    flags = ["--synthetic-steps", "40", "--shift-every", "20", "--real-steps", "30", "--updates-per-task", "2"]
    flags += ["--round-trip", "10,10", "--every", "20", "--json", str(tmp_path / "numbers.json")]
    done = subprocess.run([sys.executable, "-c", hide, IMPLEMENTATIONS, *flags], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "pytorch-optimizer not installed" in done.stderr and "### State-dict round trip" in done.stdout
    numbers = json.loads((tmp_path / "numbers.json").read_text())
    assert numbers["versions"]["trac-optimizer"] == "0.0.2" and numbers["versions"]["pytorch-optimizer"] is None
    assert set(numbers["sequences"]) == {"synthetic", "quadratic", "real"}
    for name, sequence in numbers["sequences"].items():
        # ours replayed open loop lands where its closed loop did, and that where the recording PPO run did
        assert all(value is True for key, value in sequence["checks"].items() if key != "ppo_updates"), name
        scales = sequence["open_loop"]["scale"]
        ours, theirs = scales["ours"], scales["trac-optimizer"]
        assert ours[0] == 0.0 and 0 < theirs[0] < 2e-7  # S_1: h_1 = 0 for ours; theirs from sigma's start at 1e-8
        assert abs(ours[1] - theirs[1]) < 1e-5 * abs(ours[1])  # S_2, from the first non-zero h: 6 eps in magnitude in both
        assert len(ours) == sequence["steps"] == (30 if name == "real" else 40)
        variants = sequence["variants"]
        assert variants["paper"]["ours"]["median_rel_scale"] < 1e-5  # no switch: plain TRAC, ours
        assert variants["all three"]["trac-optimizer"]["median_rel_scale"] < 1e-2  # with all three, the package's
        assert set(scales["recover"]) == {0.0}  # recovering the base iterate with sigma at 0: S never leaves 0
    assert numbers["sequences"]["quadratic"]["closed_loop"]["summary"]["ours"]["first_after_step_1"] is not None
    trips = {(row["sequence"], row["implementation"], row["via"]): row for row in numbers["round_trip"]}
    for name in numbers["sequences"]:
        assert trips[(name, "ours", "state_dict()")]["exact"] and trips[(name, "ours", "state_dict()")]["grad_enabled_after"]
        package = trips[(name, "trac-optimizer", "state_dict()")]
        assert package["loaded"] and package["error"].startswith("KeyError") and package["grad_enabled_after"] is False
        assert trips[(name, "trac-optimizer", "the scripts' optimizer_state")]["exact"]
    assert abs(numbers["base_step_order"]["trac-optimizer"]["ratio"] - 1) < 1e-3  # S scales its base step
