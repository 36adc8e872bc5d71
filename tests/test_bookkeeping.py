"""The run bookkeeping the lifelong scripts share: one block, the same behaviour. The first test checks
that the block is byte-identical; its logic is then tested on one script, and each script's own
wiring into it (validation, sizes, warm start, checkpoint name, resume) on every script.

Every refusal must be one line on stderr with exit code 2, within seconds and before any
environment starts; resumes take the run's own flags; no run dir is ever shared or silently lost.
The refusal cases of one script run in parallel (most of their time is importing torch).
"""

import ast
import builtins
import json
import math
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

from run_files import ENV, REPO, SCRIPTS, TINY, TINY_UPDATES, finish, read_metrics, read_summary, run, start, untimed

BLOCK_START = "# Run bookkeeping: run dir, metrics, checkpoint, resume, signals, summary, W&B."
BLOCK_END = "# End of the run bookkeeping."
# Flags of a size no machine here holds: a million envs (a task long enough for their batch).
HUGE = {
    "ppo_control_lifelong.py": ["--num-envs", "1000000"],
    "ppo_procgen_lifelong.py": ["--num-envs", "100000", "--steps-per-task", "1000000000"],
    "ppo_atari_lifelong.py": ["--num-envs", "100000", "--steps-per-task", "1000000000"],
    "ppo_minatar_lifelong.py": ["--num-envs", "100000000", "--steps-per-task", "100000000000"],
}
LONG_WARM_START = {
    "ppo_control_lifelong.py": ["--warmstart-updates", "6"],
    "ppo_procgen_lifelong.py": ["--warmstart-steps", "384"],
    "ppo_atari_lifelong.py": ["--warmstart-steps", "384"],
    "ppo_minatar_lifelong.py": ["--warmstart-steps", "384"],
}


@pytest.fixture(scope="module")
def completed_runs(tmp_path_factory):
    """One tiny completed run of each script (checkpoint every 2 updates), run side by side."""
    root = tmp_path_factory.mktemp("completed")
    processes = {
        script: start(script, *TINY[script], "--checkpoint-every", "2", "--run-dir", str(root / script)) for script in SCRIPTS
    }
    for script, process in processes.items():
        rc, stdout, stderr = finish(process)
        assert rc == 0, stderr[-3000:]
        lines = stdout.strip().splitlines()
        # The run dir is named before any work starts; speed is not reported until it can be measured.
        assert lines[0] == f"{script}: updates 1-{TINY_UPDATES}, outputs in {root / script}", (script, stdout)
        assert lines[1].startswith("task 0 (of 0-1) ") and lines[1].endswith(" sps -"), (script, stdout)
        assert lines[-1].startswith("done: cumulative_reward"), (script, stdout)
    return {script: root / script for script in SCRIPTS}


def test_the_bookkeeping_block_is_byte_identical_in_every_script():
    blocks = []
    for script in SCRIPTS:
        with open(os.path.join(REPO, script)) as f:
            source = f.read()
        assert source.count(BLOCK_START) == 1 and source.count(BLOCK_END) == 1, script
        blocks.append(source[source.index(BLOCK_START) : source.index(BLOCK_END)])
    assert all(block == blocks[0] for block in blocks)
    assert 200 < len(blocks[0].splitlines()) <= 266  # the whole block (as ruff formats it), not a stub; and short


def test_each_script_reads_top_down_the_algorithm_before_the_bookkeeping():
    # Args, the agent, the optimizer and main() first, the loop starting by line 420; then the block, which reads no name
    # of its script but the modules every script imports: it is handed Args, validate_args and memory_needs.
    shared_modules = {"dataclasses", "math", "os", "signal", "sys", "time", "torch", "__file__"}
    for script in SCRIPTS:
        with open(os.path.join(REPO, script)) as f:
            source = f.read()
        lines = source.splitlines()
        starts = (
            "class Args:",
            "class Agent(",
            "def make_optimizer(",
            "def main():",
            BLOCK_START,
            'if __name__ == "__main__":',
        )
        at = [next(i for i, line in enumerate(lines, 1) if line.startswith(start)) for start in starts]
        assert at == sorted(at) and at[3] <= 420, (script, at)
        assert lines[-2:] == ['if __name__ == "__main__":', "    main()"], script
        block = [node for node in ast.parse(source).body if at[4] <= node.lineno < at[5]]
        nodes = [node for statement in block for node in ast.walk(statement)]
        bound = {node.id for node in nodes if isinstance(node, ast.Name) and not isinstance(node.ctx, ast.Load)}
        bound |= {node.arg for node in nodes if isinstance(node, ast.arg)}
        bound |= {node.name for node in nodes if isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.ExceptHandler))}
        bound |= {
            (alias.asname or alias.name).split(".")[0]
            for node in nodes
            if isinstance(node, ast.Import)
            for alias in node.names
        }
        read = {node.id for node in nodes if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load)}
        assert read - bound - set(dir(builtins)) <= shared_modules, script
        parse_cli = next(node for node in block if isinstance(node, ast.FunctionDef) and node.name == "parse_cli")
        assert [arg.arg for arg in parse_cli.args.args] == ["Args", "validate_args", "memory_needs"]


def test_the_shared_args_have_one_order_and_one_docstring():
    def fields(script):
        with open(os.path.join(REPO, script)) as f:
            source = f.read()
        body = source[source.index("class Args:") : source.index("\n\n\n", source.index("class Args:"))]
        return re.findall(r"\n    (\w+): .*\n    \"\"\"(.*)\"\"\"", body)

    shared = (
        "exp_name",
        "seed",
        "torch_deterministic",
        "cuda",
        "track",
        "wandb_project_name",
        "wandb_entity",
        "optimizer",
        "learning_rate",
        "adam_eps",
        "trac_betas",
        "trac_eps",
        "num_envs",
        "num_steps",
        "update_epochs",
        "gamma",
        "gae_lambda",
        "clip_coef",
        "clip_vloss",
        "norm_adv",
        "ent_coef",
        "vf_coef",
        "max_grad_norm",
        "run_dir",
        "checkpoint_every",
        "resume",
    )
    docs = [dict(fields(script)) for script in SCRIPTS]
    orders = [[name for name, _ in fields(script) if name in shared] for script in SCRIPTS]
    assert all(order == orders[0] for order in orders) and len(orders[0]) == len(shared)
    for name in shared:
        if name not in ("optimizer", "learning_rate", "adam_eps", "trac_betas", "trac_eps", "num_envs", "num_steps"):
            # control's episode mode, frozen policy, Mechanic and the authors' TRAC say more
            assert all(doc[name] == docs[0][name] for doc in docs), name
    assert (
        docs[1]["num_steps"] == docs[2]["num_steps"].replace("2000", "1000") and docs[3]["num_steps"] == docs[2]["num_steps"]
    )


def malicious_checkpoint(path, marker):
    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save({"script": "x", "payload": Payload()}, path)


# Refusals whose check is the script's own: its validation, its memory estimate, its warm start and
# its name in the checkpoint (each also shows that the script refuses before it builds an env).
SCRIPT_SPECIFIC_REFUSALS = (
    "non-finite learning rate",
    "no memory for the size",
    "warm start longer than the run",
    "checkpoint of another script",
    "negative seed",
    "seed of 2**32",
    "a billion tasks",
    "a beta of 1",
    "betas that are not numbers",
    "a TRAC flag with adam",
    "a batch of one",
)


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_refusal_is_one_line_with_exit_code_2_before_any_env_starts(script, completed_runs, tmp_path):
    other = completed_runs[SCRIPTS[(SCRIPTS.index(script) + 1) % len(SCRIPTS)]]
    own = completed_runs[script]
    names = ("garbage", "truncated", "foreign", "crafted", "short", "empty", "swapped rows", "another run's summary")
    dirs = {name: tmp_path / name for name in names}
    for path in dirs.values():
        path.mkdir()
    (dirs["garbage"] / "checkpoint.pt").write_bytes(b"not a checkpoint at all")
    data = (own / "checkpoint.pt").read_bytes()
    (dirs["truncated"] / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    shutil.copy(other / "checkpoint.pt", dirs["foreign"] / "checkpoint.pt")
    marker = tmp_path / "code_ran"
    malicious_checkpoint(dirs["crafted"] / "checkpoint.pt", marker)
    for name in ("checkpoint.pt", "summary.json", "metrics.jsonl"):
        shutil.copy(own / name, dirs["short"] / name)
    metrics_before = b"".join((own / "metrics.jsonl").read_bytes().splitlines(keepends=True)[:3])
    (dirs["short"] / "metrics.jsonl").write_bytes(metrics_before)  # the checkpoint is at update 6
    for name in ("swapped rows", "another run's summary"):
        shutil.copytree(own, dirs[name], dirs_exist_ok=True)
    rows = (own / "metrics.jsonl").read_bytes().splitlines(keepends=True)
    (dirs["swapped rows"] / "metrics.jsonl").write_bytes(b"".join([rows[0], rows[2], rows[1], *rows[3:]]))  # same length
    summary = read_summary(own) | {"run_id": "0123456789abcdef"}  # as if checkpoint.pt were copied in from another run
    (dirs["another run's summary"] / "summary.json").write_text(json.dumps(summary))
    (tmp_path / "a_file").write_text("")
    dirs["no metrics"] = tmp_path / "no metrics"
    shutil.copytree(own, dirs["no metrics"])
    (dirs["no metrics"] / "metrics.jsonl").unlink()
    fresh = tmp_path / "fresh"
    tiny = TINY[script]
    cases = {
        "non-finite learning rate": (tiny + ["--learning-rate", "inf", "--run-dir", str(fresh)], "finite"),
        "negative seed": (tiny + ["--seed", "-1", "--run-dir", str(fresh)], "--seed must be in [0, 2**32)"),
        "seed of 2**32": (tiny + ["--seed", str(2**32), "--run-dir", str(fresh)], "--seed must be in [0, 2**32)"),
        "a billion tasks": (
            tiny + ["--num-tasks", "1000000000", "--run-dir", str(fresh)],
            "--num-tasks 1000000000 needs about",
        ),
        "no memory for the size": (tiny + HUGE[script] + ["--run-dir", str(fresh)], "GiB"),
        "warm start longer than the run": (
            tiny + ["--optimizer", "trac"] + LONG_WARM_START[script] + ["--run-dir", str(fresh)],
            "leaves no update for TRAC",
        ),
        "a beta of 1": (tiny + ["--trac-betas", "0.9,1", "--run-dir", str(fresh)], "--trac-betas must be"),
        "betas that are not numbers": (tiny + ["--trac-betas", "0.9 0.99", "--run-dir", str(fresh)], "--trac-betas must be"),
        "a TRAC flag with adam": (
            tiny + ["--optimizer", "adam", "--trac-eps", "1e-4", "--run-dir", str(fresh)],
            "--trac-eps needs --optimizer trac",
        ),
        "run dir through a file": (tiny + ["--run-dir", str(tmp_path / "a_file" / "run")], "cannot write"),
        "run dir holding a run": (tiny + ["--run-dir", str(own)], "already holds a run"),
        "garbage checkpoint": (["--resume", str(dirs["garbage"])], "cannot be read"),
        "truncated checkpoint": (["--resume", str(dirs["truncated"])], "cannot be read"),
        "checkpoint of another script": (["--resume", str(dirs["foreign"])], f"checkpoint of {other.name}"),
        "crafted checkpoint": (["--resume", str(dirs["crafted"])], "cannot be read"),
        "metrics shorter than the checkpoint": (
            ["--resume", str(dirs["short"])],
            "is shorter than at the checkpoint of update 6",
        ),
        "an episode of 10**12 steps": (
            tiny + ["--max-episode-steps", str(10**12), "--run-dir", str(fresh)],
            "--num-envs 2 x --max-episode-steps 1000000000000 needs about",
        ),
        "metrics deleted": (["--resume", str(dirs["no metrics"])], "is shorter than at the checkpoint"),
        "empty dir": (["--resume", str(dirs["empty"])], "no run of"),
        "rows edited by hand": (["--resume", str(dirs["swapped rows"])], "rows are not those of the checkpoint"),
        "another run's checkpoint": (["--resume", str(dirs["another run's summary"])], "is not this run's: its run id is"),
        "an empty run dir name": (tiny + ["--run-dir", ""], "--run-dir must be a directory, got ''"),
        "an empty resume dir name": (["--resume", ""], "--resume must be a directory, got ''"),
        "an experiment name with a /": (tiny + ["--exp-name", "a/b"], "--exp-name must be a name without /, got 'a/b'"),
        "schedule change on resume": (["--resume", str(own), "--num-tasks", "5"], "--num-tasks cannot change"),
        "algorithm change on resume": (["--resume", str(own), "--learning-rate", "0.5"], "--learning-rate cannot change"),
        "another run dir beside resume": (
            ["--resume", str(own), "--run-dir", str(fresh)],
            f"--run-dir {fresh} cannot be given beside --resume {own}",
        ),
        "a store-delta flag without mechanic": (
            tiny + ["--optimizer", "trac", "--mechanic-store-delta", "--run-dir", str(fresh)],
            "--mechanic-store-delta needs --optimizer mechanic",
        ),
        "a shift scale without a shift": (
            tiny + ["--shift", "none", "--shift-scale", "1", "--run-dir", str(fresh)],
            "--shift-scale needs --shift observation",
        ),
        "a shift distribution with gravity": (
            tiny + ["--shift", "gravity", "--shift-distribution", "uniform", "--run-dir", str(fresh)],
            "--shift-distribution needs --shift",
        ),
    }
    if script != SCRIPTS[0]:  # the vision scripts normalize advantages over the batch: one step gives NaN
        cases["a batch of one"] = (
            tiny + ["--num-envs", "1", "--num-steps", "1", "--num-minibatches", "1", "--run-dir", str(fresh)],
            "batch 1 (--num-envs 1 x --num-steps 1) is too small",
        )
    if script != SCRIPTS[0]:  # the rest is the shared block's code: the first script shows it
        cases = {name: case for name, case in cases.items() if name in SCRIPT_SPECIFIC_REFUSALS}
    began = time.time()
    processes = {name: start(script, *flags) for name, (flags, _) in cases.items()}
    for name, process in processes.items():
        rc, stdout, stderr = finish(process)
        lines = stderr.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), (name, rc, stderr[-2000:])
        assert cases[name][1] in lines[0], (name, lines[0])
    assert time.time() - began < 300  # a hang guard: 36 processes that only import, on a busy 2-core machine
    assert not fresh.exists() and not marker.exists()
    assert (dirs["short"] / "metrics.jsonl").read_bytes() == metrics_before  # nothing rewritten
    assert read_summary(own)["completed"] is True


@pytest.mark.parametrize("script", SCRIPTS)
def test_resume_keeps_the_runs_flags_and_allows_the_safe_ones(script, completed_runs, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(completed_runs[script], run_dir)
    files = {path.name: path.read_bytes() for path in run_dir.iterdir()}
    # The run's own values may be restated; --checkpoint-every and --cuda may change. It is complete:
    # one line says so, nothing is recomputed or rewritten (it used to print "updates 7-6" and rewrite
    # its summary).
    result = run(script, "--resume", str(run_dir), "--num-tasks", "2", "--checkpoint-every", "1", "--no-cuda")
    stdout, stderr = result.stdout, result.stderr
    assert stdout == f"{run_dir} holds a completed run ({TINY_UPDATES} updates): nothing to resume\n" and stderr == ""
    assert {path.name: path.read_bytes() for path in run_dir.iterdir()} == files


@pytest.mark.parametrize("damage", ["missing", "damaged"])
def test_a_lost_summary_beside_its_checkpoint_is_rewritten_from_it(damage, completed_runs, tmp_path):
    script = SCRIPTS[0]  # the shared block's code: one script shows it
    run_dir = tmp_path / "run"
    shutil.copytree(completed_runs[script], run_dir)
    before, metrics = read_summary(run_dir), (run_dir / "metrics.jsonl").read_bytes()
    if damage == "missing":
        (run_dir / "summary.json").unlink()
    else:
        (run_dir / "summary.json").write_text('{"script": ')
    result = run(script, "--resume", str(run_dir), "--no-cuda")
    why = "missing" if damage == "missing" else "damaged (JSONDecodeError)"
    assert f"notice: {run_dir / 'summary.json'} is {why}: rewritten from {run_dir / 'checkpoint.pt'}" in result.stderr
    after = read_summary(run_dir)
    assert after["completed"] is True and (run_dir / "metrics.jsonl").read_bytes() == metrics
    for key in ("run_id", "updates", "cumulative_reward", "task_mean_return", "final_scale"):
        assert after[key] == before[key], key
    assert after["args"] == before["args"] | {"resume": str(run_dir), "run_dir": str(run_dir)}


def test_a_run_killed_before_its_first_checkpoint_resumes_by_starting_over(completed_runs, tmp_path):
    script = SCRIPTS[0]  # the start-over logic is the shared block's: one script shows it
    run_dir = tmp_path / "run"
    flags = [*TINY[script], "--checkpoint-every", "0", "--run-dir", str(run_dir)]
    process = start(script, *flags, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (run_dir / "metrics.jsonl").exists() or not (run_dir / "metrics.jsonl").read_text().count("\n"):
        assert process.poll() is None and time.time() < deadline
        time.sleep(0.02)
    process.kill()
    process.wait(timeout=60)
    assert not (run_dir / "checkpoint.pt").exists() and read_summary(run_dir)["completed"] is False
    # The same command refuses the dir; --resume starts the run over and says so.
    rc, _, stderr = finish(start(script, *TINY[script], "--run-dir", str(run_dir)))
    assert rc == 2 and "already holds a run; continue it with --resume" in stderr
    stderr = run(script, "--resume", str(run_dir)).stderr
    assert "has no checkpoint yet: starting the run over from update 1" in stderr
    rows = read_metrics(run_dir)
    assert [r["update"] for r in rows] == list(range(1, TINY_UPDATES + 1))
    # Same seed, same flags, from the start: the uninterrupted run's numbers (its checkpoint interval aside).
    assert untimed(rows) == untimed(read_metrics(completed_runs[script]))
    assert read_summary(run_dir)["completed"] is True


def test_default_run_dirs_never_collide(tmp_path):
    # Two identical commands started in the same second: each gets a dir of its own (runs/<run name>-<suffix>).
    # The default run dir is made in the shared block: one script shows it.
    script = "ppo_control_lifelong.py"
    flags = TINY[script] + ["--exp-name", "collide"]
    processes = [start(script, *flags, cwd=tmp_path) for _ in range(2)]
    for process in processes:
        rc, stdout, stderr = finish(process)
        assert rc == 0, stderr[-2000:]
    made = sorted(os.listdir(tmp_path / "runs"))
    assert len(made) == 2 and all(re.fullmatch(r"CartPole-v1__collide__trac__1__\d+-\w+", d) for d in made), made
    for name in made:
        assert len(read_metrics(tmp_path / "runs" / name)) == TINY_UPDATES


def test_summaries_share_their_keys(completed_runs):
    keys = [set(read_summary(completed_runs[script])) for script in SCRIPTS]
    assert all(key_set == keys[0] for key_set in keys)
    assert {
        "script",
        "run_id",
        "env_id",
        "optimizer",
        "seed",
        "num_tasks",
        "updates_per_task",
        "steps_per_task",
        "updates",
        "total_timesteps",
        "completed",
        "cumulative_reward",
        "task_mean_return",
        "final_scale",
        "wall_time_s",
        "sps",
        "code",
        "args",
    } == keys[0]
    # Which code made the run: the commit of this checkout (clean or not) and the packages' versions.
    code = read_summary(completed_runs[SCRIPTS[0]])["code"]
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    assert code["commit"] == head and isinstance(code["clean"], bool)
    assert code["packages"]["torch"] == torch.__version__ and code["packages"]["gymnasium"]
    assert code["packages"]["trac-optimizer"] == "0.0.2"  # the authors' TRAC, a baseline of the control script
    # and the machine: the CPU, the vector kernels torch uses on it and its threads (a rerun's floats depend on them)
    assert set(code["machine"]) == {"cpu", "cpu_capability", "torch_threads"} and code["machine"]["cpu"]  # Linux here
    assert code["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert code["machine"]["torch_threads"] == 1  # the tests' runs have OMP_NUM_THREADS=1


@pytest.mark.parametrize("script", SCRIPTS)
def test_trac_runs_count_the_steps_whose_scale_was_clipped(script, completed_runs):
    rows = read_metrics(completed_runs[script])  # TRAC, the default optimizer
    for row in rows:
        assert isinstance(row["scale_clips"], int) and row["scale_clips"] >= 0, row
        if row["scale"] < 0:  # S after the update's last step: that step was clipped
            assert row["scale_clips"] >= 1, row


def test_track_without_a_wandb_login_stops_with_wandbs_error_and_leaves_no_run(tmp_path):
    script = "ppo_procgen_lifelong.py"  # the W&B start is in the shared block: one script shows it
    env = {k: v for k, v in ENV.items() if not k.startswith("WANDB_")}
    env.update(WANDB_MODE="online", WANDB_API_KEY="", HOME=str(tmp_path), WANDB_CONFIG_DIR=str(tmp_path))
    flags = [*TINY[script], "--track", "--run-dir", str(tmp_path / "run")]
    rc, _, stderr = finish(start(script, *flags, env=env))
    # W&B's own error, as the ecosystem has it (the README says so), before any env starts.
    assert rc == 1 and "wandb login" in stderr.strip().splitlines()[-1], stderr[-2000:]
    # No run files left behind (W&B may leave its logs): the same command works after `wandb login`.
    assert not any((tmp_path / "run" / name).exists() for name in ("metrics.jsonl", "summary.json", "checkpoint.pt"))
    rc, _, stderr = finish(start(script, *flags[:-3], "--run-dir", str(tmp_path / "run")))  # no --track now
    assert rc == 0, stderr[-2000:]


def test_a_run_dir_in_use_refuses_a_second_process_until_the_first_is_killed(tmp_path):
    script = SCRIPTS[0]  # the lock is the shared block's: one script shows it
    run_dir = tmp_path / "run"
    flags = TINY[script] + ["--updates-per-task", "150", "--checkpoint-every", "5"]
    first = start(script, *flags, "--run-dir", str(run_dir))
    deadline = time.time() + 240
    while not (run_dir / "checkpoint.pt").exists():
        assert first.poll() is None and time.time() < deadline, "the first run ended before the second started"
        time.sleep(0.02)
    # A --resume while the run is going, and a second run into the same dir: each refused in one line.
    for second in (start(script, "--resume", str(run_dir)), start(script, *flags, "--run-dir", str(run_dir))):
        rc, _, stderr = finish(second)
        lines = stderr.strip().splitlines()
        assert rc == 2 and len(lines) == 1, stderr[-2000:]
        assert lines[0] in (
            f"error: {run_dir} is in use by another process",
            f"error: {run_dir} already holds a run; continue it with --resume {run_dir} or pick another --run-dir",
        ), lines
    assert first.poll() is None, "the first run should still be going"
    first.kill()  # kill -9 ends the process, and with it its lock
    first.wait(timeout=60)
    assert "resuming" in run(script, "--resume", str(run_dir)).stderr
    assert [row["update"] for row in read_metrics(run_dir)] == list(range(1, 301))
    assert read_summary(run_dir)["completed"] is True


def test_a_second_ctrl_c_stops_at_once_in_one_line(tmp_path):
    script = SCRIPTS[0]  # the signal handling is the shared block's: one script shows it
    run_dir, log = tmp_path / "run", tmp_path / "stderr.log"
    # Updates of about a second (a minibatch of one row, 30 epochs), so that the second Ctrl-C comes mid-update.
    flags = TINY[script] + ["--minibatch-size", "1", "--update-epochs", "30", "--run-dir", str(run_dir)]
    with open(log, "w") as stderr:
        process = start(script, *flags, stdout=subprocess.DEVNULL, stderr=stderr)
        deadline = time.time() + 240
        while not (run_dir / "metrics.jsonl").exists() or not (run_dir / "metrics.jsonl").read_text().count("\n"):
            assert process.poll() is None and time.time() < deadline
            time.sleep(0.02)
        process.send_signal(signal.SIGINT)
        while "stopping after this update" not in log.read_text():
            assert process.poll() is None and time.time() < deadline
            time.sleep(0.01)
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=120) == 130
    lines = log.read_text().strip().splitlines()
    assert "Traceback" not in log.read_text() and len(lines) == 2, lines
    assert lines[-1].startswith("error: stopped at once, in update ") and f"--resume {run_dir}" in lines[-1], lines
    summary = read_summary(run_dir)
    assert summary["completed"] is False and len(read_metrics(run_dir)) == summary["updates"]


# Adam at lr 1e30 moves every weight by about 1e30 in its first step: a second step in the same update makes
# the weights NaN (caught after the update); a single step leaves them finite, and the next rollout's logits
# overflow (caught before sampling, where CUDA would die with a device-side assert).
DIVERGING = {  # (flags, the error, the last good update)
    "weights": {
        "ppo_control_lifelong.py": (["--minibatch-size", "8"], "the weights are not finite", 0),
        "ppo_procgen_lifelong.py": (["--update-epochs", "1"], "the weights are not finite", 0),
        "ppo_atari_lifelong.py": ([], "the weights are not finite", 0),
        "ppo_minatar_lifelong.py": ([], "the weights are not finite", 0),
    },
    "logits": {
        "ppo_control_lifelong.py": (
            ["--minibatch-size", "1000", "--update-epochs", "1"],
            "the policy's logits are not finite",
            1,
        ),
        "ppo_procgen_lifelong.py": (
            ["--update-epochs", "1", "--num-minibatches", "1"],
            "the policy's logits are not finite",
            1,
        ),
        "ppo_atari_lifelong.py": (["--num-minibatches", "1"], "the policy's logits are not finite", 1),
        "ppo_minatar_lifelong.py": (
            ["--num-minibatches", "1", "--update-epochs", "1"],
            "the policy's logits are not finite",
            1,
        ),
    },
}


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("case", DIVERGING)
def test_a_diverged_policy_stops_in_one_line_and_resumes_from_the_last_good_checkpoint(script, case, tmp_path):
    flags, error, last_good = DIVERGING[case][script]
    run_dir = tmp_path / "run"
    rc, _, stderr = finish(
        start(
            script,
            *TINY[script],
            *flags,
            "--no-cuda",
            "--optimizer",
            "adam",
            "--learning-rate",
            "1e30",
            "--checkpoint-every",
            "1",
            "--run-dir",
            str(run_dir),
        )
    )
    lines = stderr.strip().splitlines()
    assert rc == 1 and len(lines) == 1, stderr[-2000:]  # no traceback, no CUDA assert
    saved = f"the checkpoint of update {last_good}" if last_good else "no checkpoint yet"
    tail = f", in update {last_good + 1}/{TINY_UPDATES}; {run_dir} holds its metrics and {saved}: continue with --resume "
    tail += str(run_dir)
    assert lines[0].startswith(f"error: {error} (the updates diverged") and lines[0].endswith(tail), lines[0]
    if case == "logits":  # the weights are finite but huge: the error says how large (one Adam step of lr 1e30)
        assert float(re.search(r"a weight reached (\S+)\)", lines[0]).group(1)) > 1e25, lines[0]
    rows, summary = read_metrics(run_dir), read_summary(run_dir)
    assert summary["completed"] is False and summary["updates"] == len(rows) == last_good
    assert all(math.isfinite(row[key]) for row in rows for key in ("policy_loss", "value_loss", "entropy"))
    if last_good:  # the last checkpoint is the last good update's, and the run resumes from there (to diverge again)
        checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=True)
        assert checkpoint["update"] == last_good
        assert all(torch.isfinite(weight).all() for weight in checkpoint["agent"].values())
        rc, _, stderr = finish(start(script, "--resume", str(run_dir), "--no-cuda"))
        assert rc == 1 and f"resuming {run_dir} after update {last_good}" in stderr
        assert stderr.strip().splitlines()[-1] == lines[0]
    else:
        assert not (run_dir / "checkpoint.pt").exists()


def test_a_completed_run_is_never_started_over_nor_touched_by_resume(completed_runs, tmp_path):
    # Without a checkpoint (--checkpoint-every 0, or a copy collect.py made): it used to start over.
    script = SCRIPTS[0]  # the shared block's logic: one script shows it
    run_dir, copy = tmp_path / "run", tmp_path / "collected"
    run(script, *TINY[script], "--checkpoint-every", "0", "--run-dir", str(run_dir))
    assert not (run_dir / "checkpoint.pt").exists() and read_summary(run_dir)["completed"] is True
    tool = [sys.executable, os.path.join(REPO, "experiments", "collect.py"), str(tmp_path), str(copy)]
    subprocess.run(tool, check=True, capture_output=True, cwd=REPO)
    copy = copy / "run"
    assert (copy / "metrics.jsonl.gz").exists() and not (copy / "metrics.jsonl").exists()
    other = completed_runs[script]
    for path in (run_dir, copy, other):
        files = {p.name: p.read_bytes() for p in path.iterdir()}
        for flags in (["--resume", str(path)], ["--resume", str(path), "--run-dir", str(path)]):  # its own dir
            result = run(script, *flags)
            stdout, stderr = result.stdout, result.stderr
            assert stdout == f"{path} holds a completed run ({TINY_UPDATES} updates): nothing to resume\n", stdout
            assert stderr == "" and {p.name: p.read_bytes() for p in path.iterdir()} == files
    # Another run's dir beside --resume: refused, and neither dir is touched.
    files = {p.name: p.read_bytes() for p in other.iterdir()}
    rc, _, stderr = finish(start(script, "--resume", str(run_dir), "--run-dir", str(other)))
    assert (
        rc == 2
        and stderr == f"error: --run-dir {other} cannot be given beside --resume {run_dir}: a run continues in its own dir\n"
    ), stderr
    assert {p.name: p.read_bytes() for p in other.iterdir()} == files


def file_size_limit(limit):
    """For Popen(preexec_fn=...): no file of the process may grow past `limit` bytes, the write failing with
    EFBIG (SIGXFSZ ignored), as a full disk fails it: the test's stand-in for a small tmpfs."""

    def limit_file_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    return limit_file_size


def strict_rows(run_dir):
    def refuse_constant(name):
        raise ValueError(f"{name} is not strict JSON")

    with open(run_dir / "metrics.jsonl") as f:
        return [json.loads(line, parse_constant=refuse_constant) for line in f]


@pytest.mark.parametrize("case", ["checkpoint too large", "metrics row cut short"])
def test_a_write_that_fails_stops_in_one_line_with_consistent_files_and_resumes(case, tmp_path):
    # A checkpoint is ~1.4 MB, the summary ~2 KB, a row ~300 bytes: a checkpoint that does not fit, or a
    # metrics.jsonl that fills the room after a dozen rows (and a row written in part).
    script, run_dir = SCRIPTS[0], tmp_path / "run"
    flags, limit = {
        "checkpoint too large": (["--checkpoint-every", "3"], 100_000),
        "metrics row cut short": (["--checkpoint-every", "0"], 4_000),
    }[case]
    flags = [*TINY[script], "--updates-per-task", "30", "--max-episode-steps", "20", *flags, "--run-dir", str(run_dir)]
    process = start(script, *flags, preexec_fn=file_size_limit(limit))
    rc, _, stderr = finish(process)
    rows, summary = strict_rows(run_dir), read_summary(run_dir)
    updates = 3 if case == "checkpoint too large" else len(rows)
    path = run_dir / ("checkpoint.pt" if case == "checkpoint too large" else "metrics.jsonl")
    assert rc == 2 and stderr == (
        f"error: [Errno 27] File too large: '{path}', in update {updates + 1}/60; {run_dir} "
        f"holds its metrics and no checkpoint yet: continue with --resume {run_dir}\n"
    ), stderr
    assert 2 < len(rows) == updates == summary["updates"] and summary["completed"] is False
    assert [row["update"] for row in rows] == list(range(1, updates + 1))
    assert sorted(p.name for p in run_dir.iterdir()) == ["metrics.jsonl", "summary.json"]  # no .tmp left
    # With room again, --resume finishes it (from the start: there was no checkpoint).
    run(script, "--resume", str(run_dir))
    assert len(strict_rows(run_dir)) == 60 and read_summary(run_dir)["completed"] is True


def test_metrics_rows_are_strict_json(tmp_path):
    # Rewards scaled to 1e308 overflow the value targets: the losses are not finite (TRAC skips those steps).
    script, run_dir = SCRIPTS[0], tmp_path / "run"
    run(
        script, *TINY[script], "--num-tasks", "1", "--max-episode-steps", "20", "--reward-scale", "1e308", "--run-dir", run_dir
    )
    rows = strict_rows(run_dir)  # no NaN or Infinity token
    assert len(rows) == 3 and all(row["value_loss"] is None and row["nonfinite_steps"] > 0 for row in rows)
    assert math.isfinite(rows[-1]["entropy"])
    json.loads((run_dir / "summary.json").read_text(), parse_constant=lambda name: pytest.fail(name))


def test_ctrl_c_while_importing_is_one_line_and_exit_code_130(tmp_path):
    script = SCRIPTS[0]
    process = start(script, *TINY[script], "--run-dir", str(tmp_path / "run"))
    deadline = time.time() + 120
    while "libtorch" not in open(f"/proc/{process.pid}/maps").read():  # inside `import torch`
        assert process.poll() is None and time.time() < deadline
        time.sleep(0.005)
    process.send_signal(signal.SIGINT)
    rc, stdout, stderr = finish(process)
    assert rc == 130 and stdout == "" and stderr.strip() == "interrupted while starting", (rc, stderr[-2000:])
    assert not (tmp_path / "run").exists()
