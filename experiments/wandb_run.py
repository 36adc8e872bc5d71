"""Run one point of the grid: the entry point `wandb agent` calls for a sweep of wandb_sweep.py.

    python experiments/wandb_run.py --script ppo_control_lifelong.py --env CartPole-v1 --method trac \\
        --seed 3 --out runs/sweep [--extra "--num-tasks 10"] [--dry-run]

It translates the method to the script's flags with sweep.py's table, writes the same run dir as
sweep.py (<out>/<env>/<method>/seed<k>) and adds --track, so the script's wandb.init joins the run
the agent opened. Like sweep.py, it skips a completed run, resumes one with a checkpoint and starts
any other over. SIGTERM (the agent stopping a run) and Ctrl-C reach the script as one SIGINT each:
it saves a checkpoint and exits, and the next agent to draw this point resumes it.
"""

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys

from sweep import (
    METHOD_PARAMETERS,
    METHODS,
    check_parameters,
    check_script_has_flags,
    clear_stale_files,
    fail,
    lock_run_dir,
    parameter_type,
    parse_method_specs,
    plan_run,
    record_command,
    resolve_script,
    run_state,
    start_over_problem,
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", required=True)
    parser.add_argument("--env", required=True, help="env id; for Atari and MinAtar the --games value (Game+Game for a list)")
    parser.add_argument("--method", required=True, help=f"one of {', '.join(METHODS)} or a name in --define")
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--out", default="runs/sweep")
    for arg, default in METHOD_PARAMETERS.items():
        parser.add_argument("--" + arg.replace("_", "-"), type=parameter_type(arg), default=default)
    parser.add_argument("--extra", default="", help="flags for the script, one string")
    parser.add_argument("--define", default="{}", help='custom methods as JSON: {"name": "--flag value ..."}')
    parser.add_argument("--project", default="trac-lifelong", help="the W&B project (the sweep's)")
    parser.add_argument("--entity", default=None)
    parser.add_argument("--python", default=sys.executable)
    parser.add_argument("--dry-run", action="store_true", help="print what would run; run nothing")
    args = parser.parse_args()
    try:
        custom = json.loads(args.define)
    except ValueError:
        fail(f"--define is not JSON: {args.define!r}")
    if not isinstance(custom, dict) or not all(isinstance(flags, str) for flags in custom.values()):
        fail(f'--define must be a JSON object of custom methods, {{"name": "--flag value ..."}}, got {args.define!r}')
    try:
        extra = shlex.split(args.extra)
    except ValueError as error:  # an unbalanced quote
        fail(f"--extra {args.extra!r}: {error}")
    if custom:  # as sweep.py checks its own: a name and flags that make a run dir of the grid's
        parse_method_specs([f"{name}={flags}" for name, flags in custom.items()])
    if args.method not in METHODS and args.method not in custom:
        fail(f"unknown method {args.method!r}; choose from {', '.join([*METHODS, *custom])}")
    script = resolve_script(args.script)
    parameters = {arg: getattr(args, arg) for arg in METHOD_PARAMETERS}
    check_parameters([args.method], custom, parameters)
    check_script_has_flags(script, [args.method], custom, parameters)
    tracking = ["--track", "--wandb-project-name", args.project]
    tracking += ["--wandb-entity", args.entity] if args.entity else []
    run = plan_run(args.python, script, args.env, args.method, args.seed, args.out, extra + tracking, custom, parameters)
    state, problem = run_state(run, custom)
    command = run.resume_command if state == "resume" else run.start_command
    if state in ("conflict", "changed"):
        fail(problem)
    if state == "completed":
        print(f"skip {run.name}: completed ({run.run_dir})")
        return 0
    print(f"{state} {run.name}: {shlex.join(command)}", flush=True)
    if args.dry_run:
        return 0
    try:
        os.makedirs(run.run_dir, exist_ok=True)
    except OSError as error:  # a path through a file, a read-only disk
        fail(f"cannot make {run.run_dir}: {error.strerror or error}")
    if state == "start":  # under the run's own lock: a dir that another process holds is left as it is
        lock = lock_run_dir(run.run_dir)
        if lock is None:
            fail(f"{run.run_dir} is in use by another process: left as it is")
        problem = start_over_problem(run.run_dir)  # what it holds now, under the lock
        if problem:
            fail(f"{problem}: left as it is")
        clear_stale_files(run.run_dir)
        record_command(run)
        os.close(lock)
    # Its own session, so a terminal Ctrl-C reaches it once, through us, not twice.
    process = subprocess.Popen(command, start_new_session=True)

    def forward(signum, frame):
        try:
            process.send_signal(signal.SIGINT)
        except ProcessLookupError:
            pass

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    return process.wait()


if __name__ == "__main__":
    sys.exit(main())
