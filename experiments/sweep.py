"""Run a grid of lifelong PPO runs on this machine, a pool of worker processes at a time.

    python experiments/sweep.py --script ppo_control_lifelong.py --envs CartPole-v1,Acrobot-v1 \\
        --methods adam,trac,crelu,l2init,layernorm,reset --seeds 1-5 --workers 2 --out runs/sweep \\
        -- --num-tasks 10            (flags after "--" go to every run)

Each run writes the run dir <out>/<env>/<method>/seed<k> and its terminal output to <run dir>.log.
Running the same command again skips the runs whose summary.json says completed, resumes those
with a checkpoint.pt (--resume) and starts the others over, so it finishes an interrupted sweep.
Ctrl-C stops every run after its current update (each saves a checkpoint); Ctrl-C again stops them
at once. For Atari and MinAtar the env axis is --games (Atari: atari6,atari9 or Qbert+Bowling,
MinAtar: Breakout+SpaceInvaders; `+` stands for the commas of a game list).

The method table and method_of() below are also how aggregate.py, plot.py and wandb_run.py name
methods: a run dir's name and the table's column come from the same function.
"""

import argparse
import fcntl
import json
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A method is an optimizer plus baseline flags. A placeholder {arg} is filled from the sweep's flag of
# that name (--l2-init-coef, --weight-decay, --learning-rate, --trac-eps, --trac-betas), with these
# defaults; such a method's runs are named <method>-<value> unless the value is the default. A parameter
# without a default (learning_rate) must be given when a method uses it, and its runs always carry the
# value: adam_lr-0.001. A list value names its runs with + for its commas: trac_betas-0.9+0.99+0.999.
TRAC_BETAS = "0.9,0.99,0.999,0.9999,0.99999,0.999999"  # the scripts' --trac-betas default
METHOD_PARAMETERS = {
    "l2_init_coef": 1.0,
    "weight_decay": 0.01,
    "learning_rate": None,
    "trac_eps": 1e-8,
    "trac_betas": TRAC_BETAS,
}
# New methods go at the end: a method's place in the table is its column and its colour in the plots.
METHODS = {
    "adam": "--optimizer adam",
    "trac": "--optimizer trac",
    "mechanic": "--optimizer mechanic",
    "crelu": "--optimizer adam --activation crelu",
    "layernorm": "--optimizer adam --layer-norm",
    "l2init": "--optimizer adam --l2-init-coef {l2_init_coef}",
    "adamw": "--optimizer adam --weight-decay {weight_decay}",
    "reset": "--optimizer adam --reset-on-shift",
    "plasticity": "--optimizer adam --plasticity-injection",
    "warmstart": "--optimizer trac --warmstart-updates 30",
    "trac_layernorm": "--optimizer trac --layer-norm",
    "trac_crelu": "--optimizer trac --activation crelu",
    "adam_lr": "--optimizer adam --learning-rate {learning_rate}",
    # Mechanic storing its base iterate (mechanic-pytorch's store_delta=True) instead of recovering it.
    "mechanic_delta": "--optimizer mechanic --mechanic-store-delta",
    # TRAC's own inputs: its base's lr, its tuners' eps and betas; then the authors' TRAC (control only).
    "trac_lr": "--optimizer trac --learning-rate {learning_rate}",
    "trac_eps": "--optimizer trac --trac-eps {trac_eps}",
    "trac_betas": "--optimizer trac --trac-betas {trac_betas}",
    "trac_official": "--optimizer trac-official",
    # The metric's floor: the initial policy, never trained (Adam at lr 0).
    "frozen": "--optimizer adam --learning-rate 0",
    # The authors' TRAC's three departures, switched on in ours (control only): sigma from 1e-8, the float32 erfi, the
    # base iterate recovered from the weights (which needs the sigma start), and all three.
    "trac_sigma": "--optimizer trac --trac-sigma-init 1e-8",
    "trac_erfi32": "--optimizer trac --trac-float32-erfi",
    "trac_recover": "--optimizer trac --trac-recover-base --trac-sigma-init 1e-8",
    "trac_departures": "--optimizer trac --trac-recover-base --trac-sigma-init 1e-8 --trac-float32-erfi",
    # L2-init at the lr of C-CHAIN's table (Tang et al. 2025), 1e-3, where the paper's is 0.01 (control only).
    "l2init_cchain": "--optimizer adam --learning-rate 0.001 --l2-init-coef {l2_init_coef}",
}
# The saved args (summary.json "args") that tell methods apart, each with its value when a method
# leaves it alone: the scripts' defaults. A script that lacks one of them runs with its default.
METHOD_ARG_DEFAULTS = {
    "activation": "leaky_relu",
    "layer_norm": False,
    "l2_init_coef": 0.0,
    "weight_decay": 0.0,
    "reset_on_shift": False,
    "plasticity_injection": False,
    "warmstart_updates": 0,
    "warmstart_steps": 0,
    "mechanic_store_delta": False,
    "trac_eps": 1e-8,
    "trac_betas": TRAC_BETAS,
    "trac_recover_base": False,
    "trac_sigma_init": 0.0,
    "trac_float32_erfi": False,
}
# Method args whose default differs between the suites (the paper's protocol: Control's lr 0.01,
# the vision suites' 1e-3), so that a run at its suite's default lr is plain `adam` in every suite.
SUITE_ARG_DEFAULTS = {
    "control": {"learning_rate": 0.01},
    "procgen": {"learning_rate": 1e-3},
    "atari": {"learning_rate": 1e-3},
    "minatar": {"learning_rate": 1e-3},
}
# The suites whose task axis is --games (a list of games, one a task), not --env-id.
GAMES_SUITES = ("atari", "minatar")


def arg_defaults(script: str) -> dict:
    """The method args and their defaults for runs of this script (its file name or path)."""
    return {**METHOD_ARG_DEFAULTS, **SUITE_ARG_DEFAULTS.get(suite_of(script), {})}


COMMAND_FILE = "sweep_command.json"  # the script and flags that started the run, recorded by the sweep
# What a run that is started over must not find: the scripts refuse a dir that holds a run.
STALE_FILES = (
    "metrics.jsonl",
    "summary.json",
    "checkpoint.pt",
    "metrics.jsonl.tmp",
    "summary.json.tmp",
    "checkpoint.pt.tmp",
    COMMAND_FILE,
)
# The args that the grid sets for every run (besides a method's own flags): neither a method nor the flags after
# "--" may set them, since the one written last would win over the other.
GRID_ARGS = ("env_id", "games", "seed", "run_dir", "resume")


def fail(message: str) -> None:
    """Refuse bad input as the scripts do: one line on stderr, exit code 2, before any work (every tool here uses it)."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def parameter_type(arg: str):
    """The type of a method parameter's sweep flag: text for a list (--trac-betas), else a number."""
    return str if isinstance(METHOD_PARAMETERS[arg], str) else float


def value_label(value) -> str:
    """A method parameter's value in a run's name: 0.001, 1e-08, and a list as 0.9+0.99+0.999."""
    return value.replace(",", "+") if isinstance(value, str) else f"{value:g}"


def parse_flags(flags: list) -> dict:
    """Script flags as {arg name: value as written}: `--l2-init-coef 5` -> l2_init_coef: "5",
    `--layer-norm` -> layer_norm: True, `--no-layer-norm` -> layer_norm: False, and a flag of several
    values (tyro's tuple and list fields) `--betas 0.9 0.99` -> betas: ["0.9", "0.99"]."""
    values, i = {}, 0
    while i < len(flags):
        if not flags[i].startswith("--"):
            raise ValueError(f"expected a --flag, got {flags[i]!r}")
        name, has_value, value = flags[i][2:].partition("=")
        end = i + 1  # past the values that follow the flag
        while not has_value and end < len(flags) and not flags[end].startswith("--"):
            end += 1
        following = flags[i + 1 : end]
        if following:
            value = following[0] if len(following) == 1 else following
        elif not has_value:
            name, value = (name[3:], False) if name.startswith("no-") else (name, True)
        values[name.replace("-", "_")] = value
        i = end
    return values


def normalized(value):
    # Saved args are typed (5.0, True, [0.9, 0.99]), flags are text ("5", "true", ["0.9", "0.99"]); compare them as values.
    if isinstance(value, (list, tuple)):
        return tuple(map(normalized, value))
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, str) and value.lower() in ("true", "false"):
        return value.lower() == "true"
    try:
        return float(value)
    except (TypeError, ValueError):
        return value


def placeholder(flag: str):
    """The arg a flag value such as "{l2_init_coef}" stands for, or None."""
    arg = flag[1:-1] if flag.startswith("{") and flag.endswith("}") else None
    return arg if arg in METHOD_PARAMETERS else None


def swept_parameter(method: str):
    """The arg a table method's placeholder sweeps (adamw: weight_decay), or None."""
    return next(filter(None, map(placeholder, shlex.split(METHODS.get(method, "")))), None)


def fill_placeholders(flags: str, parameters: dict) -> list:
    return [str(parameters[placeholder(f)]) if placeholder(f) else f for f in shlex.split(flags)]


def method_of(run_args: dict, script: str, custom: dict = None) -> str:
    """The method a run of `script` belongs to, from its args (summary.json "args", or the flags a
    sweep passes): the first custom method, then table method, whose every setting the args have
    (the method args it does not set being at their defaults; a placeholder matching any other
    value); otherwise `<optimizer>+<arg>=<value>...` listing the method args off their defaults. A
    method with a placeholder is named <method>-<value> when the value is not the sweep's default."""
    defaults = arg_defaults(script)

    def value(arg):
        return normalized(run_args.get(arg, defaults.get(arg)))

    # Custom methods first, then the table's methods that fix every value, then those with a placeholder, so that
    # frozen (adam at lr 0) is not adam_lr-0.
    table = sorted(METHODS.items(), key=lambda item: swept_parameter(item[0]) is not None)
    for name, flags in [*(custom or {}).items(), *table]:
        settings = {**defaults, **parse_flags(shlex.split(flags))}
        filled = [arg for arg, written in settings.items() if placeholder(str(written))]
        if any(arg not in defaults for arg in filled):
            continue  # a parameter this script has no default for (a fork's script): nothing to tell it by
        if all(
            value(arg) != normalized(defaults[arg]) if arg in filled else value(arg) == normalized(written)
            for arg, written in settings.items()
        ):
            if filled and value(filled[0]) != METHOD_PARAMETERS[filled[0]]:
                return f"{name}-{value_label(value(filled[0]))}"
            return name
    off_default = [
        f"{arg}={'+'.join(map(str, run_args[arg])) if isinstance(run_args[arg], list) else run_args[arg]}"
        for arg, default in defaults.items()
        if value(arg) != normalized(default)
    ]
    return "+".join([str(run_args.get("optimizer")), *off_default])


def env_label(run_args: dict) -> str:
    """The env axis value of a run: env_id, or for Atari and MinAtar its --games with `+` for commas."""
    if "games" in run_args:
        return str(run_args["games"]).replace(",", "+")
    return str(run_args["env_id"])


def suite_of(script: str) -> str:
    return os.path.basename(script).removeprefix("ppo_").removesuffix(".py").removesuffix("_lifelong")


def parse_method_specs(specs: list) -> tuple:
    """--methods items: comma-separated table names, or one custom `name=--flag value ...` each.
    Returns the names in order and the custom definitions."""
    names, custom = [], {}
    for spec in specs:
        if "=" in spec.split(" ")[0]:
            name, _, flags = spec.partition("=")
            name = name.strip()
            if not name or name in METHODS:
                fail(f"custom method {spec!r}: give it a new name (not one of {', '.join(METHODS)})")
            if name in (".", "..") or "/" in name or "\0" in name:  # its runs' dirs are <out>/<env>/<name>/seed<k>
                fail(f"custom method {name!r}: its name names its runs' folder: give it one without / that is not . or ..")
            try:
                clash = [arg for arg in parse_flags(shlex.split(flags)) if arg in GRID_ARGS]
            except ValueError as error:
                fail(f"custom method {name!r}: {error}")
            if clash:
                fail(
                    f"custom method {name!r} sets --{clash[0].replace('_', '-')}, which the grid sets itself (--envs, "
                    "--seeds and --out set the env, seed and run dir): drop it"
                )
            names.append(name)
            custom[name] = flags
        else:
            for name in filter(None, (part.strip() for part in spec.split(","))):
                if name not in METHODS:
                    fail(f"unknown method {name!r}; choose from {', '.join(METHODS)} or define name=--flag value ...")
                names.append(name)
    if len(set(names)) != len(names):
        fail(f"a method is listed twice in {', '.join(names)}")
    return names, custom


def parse_seeds(spec: str) -> list:
    seeds = []
    for part in filter(None, spec.split(",")):
        first, _, last = part.partition("-")
        try:
            seeds += list(range(int(first), int(last or first) + 1))
        except ValueError:
            fail(f"--seeds {spec!r}: write seeds like 1-5 or 1,3,8")
    if not seeds or len(set(seeds)) != len(seeds):
        fail(f"--seeds {spec!r} gives no seeds, or a seed twice")
    return seeds


def resolve_script(script: str) -> str:
    for candidate in (script, os.path.join(REPO_ROOT, script)):
        if os.path.isfile(candidate):
            return candidate
    fail(f"--script {script!r} not found (here or in {REPO_ROOT})")


def check_script_has_flags(script: str, methods: list, custom: dict, parameters: dict) -> None:
    # The vision scripts may lack the baseline flags; reading the Args fields from the source
    # says so now, rather than in every run's log after the sweep started.
    with open(script) as f:
        source = f.read()
    for method in methods:
        flags = fill_placeholders(custom[method] if method in custom else METHODS[method], parameters)
        for arg in parse_flags(flags):
            if f"\n    {arg}:" not in source:
                fail(f"method {method}: {os.path.basename(script)} has no --{arg.replace('_', '-')}")


@dataclass
class Run:
    name: str  # <env>/<method>/seed<k>
    env: str
    method: str
    seed: int
    run_dir: str
    start_command: list
    resume_command: list


def plan_run(python, script, env, method, seed, out, extra, custom, parameters) -> Run:
    flags = fill_placeholders(custom[method] if method in custom else METHODS[method], parameters)
    games = suite_of(script) in GAMES_SUITES
    env_flag_value = env.replace("+", ",") if games else env
    # The flags after "--" come last, so they win, as in the script: a method arg among them (an
    # --learning-rate) names the run as its summary.json will.
    try:
        extra_args = parse_flags(extra)
    except ValueError as error:
        fail(f"the flags after --: {error}")
    # The grid sets the env, the seed, the run dir and the method's flags: the same flag after "--" would win
    # over it, running another run than the one the grid names (and two runs in one dir).
    grid_set = {*GRID_ARGS, *parse_flags(flags)}
    clash = [name for name in extra_args if name in grid_set]
    if clash:
        fail(
            f"--{clash[0].replace('_', '-')} after -- is set by the grid itself (method {method} sets "
            f"{shlex.join(flags) or 'no flag'}; --envs, --seeds and --out set the env, seed and run dir): drop it"
        )
    label_args = {**parse_flags(flags), **extra_args, ("games" if games else "env_id"): env_flag_value}
    method_name = method_of(label_args, script, custom)
    name = f"{env_label(label_args)}/{method_name}/seed{seed}"
    if any(part in ("", ".", "..") for part in name.split("/")):  # an env `..` or `/x`, a --trac-betas `0.9/../..`
        fail(f"run {name!r}: its run dir would not be {out}/<env>/<method>/seed<k>: an env or value names another folder")
    run_dir = os.path.join(out, name)
    start = [
        python,
        script,
        "--games" if games else "--env-id",
        env_flag_value,
        *flags,
        "--seed",
        str(seed),
        "--run-dir",
        run_dir,
        *extra,
    ]
    # --resume takes every flag from the checkpoint except --cuda.
    resume = [python, script, "--resume", run_dir, *[f for f in extra if f in ("--cuda", "--no-cuda")]]
    return Run(name, env_label(label_args), method_name, seed, run_dir, start, resume)


class SummaryError(Exception):
    """A summary.json that is missing, not JSON or not a JSON object; the message names it and why."""


def read_summary(run_dir: str) -> dict:
    """The run dir's summary.json, the one way experiments/ reads it; SummaryError if it cannot be read as an object."""
    path = os.path.join(run_dir, "summary.json")
    try:
        with open(path) as f:
            summary = json.load(f)
    except (OSError, ValueError) as error:  # ValueError: not JSON, or not text at all
        raise SummaryError(f"{path} is not readable JSON ({error})") from None
    if not isinstance(summary, dict):
        raise SummaryError(f"{path} holds a {type(summary).__name__}, not a JSON object")
    return summary


def summary_or_none(run_dir: str):
    """read_summary, or None where the run dir has no readable summary (a run not started yet, or torn)."""
    try:
        return read_summary(run_dir)
    except SummaryError:
        return None


def script_and_flags(command: list) -> list:
    """What a run's command says about the run: the script's name and its flags, without the
    interpreter and --run-dir (the dir the command is read from, however it was spelled)."""
    flags, i = [], 2
    while i < len(command):
        if command[i] == "--run-dir":
            i += 2
            continue
        flags.append(command[i])
        i += 1
    return [os.path.basename(command[1])] + flags


def recorded_flags(run_dir: str):
    """script_and_flags of the command the sweep started this run with; None if none is recorded."""
    try:
        with open(os.path.join(run_dir, COMMAND_FILE)) as f:
            return script_and_flags(json.load(f)["command"])
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return None


def run_state(run: Run, custom: dict = None) -> tuple:
    """(state, problem): "completed", "resume" (a checkpoint.pt, not completed), "start" (nothing
    to continue from), "conflict" (the dir holds another run: problem says which) or "changed"
    (the sweep started it with other flags than this grid's)."""
    recorded = recorded_flags(run.run_dir)
    if recorded is not None and recorded != script_and_flags(run.start_command):
        return "changed", f"{run.name} was started with {shlex.join(recorded)}"
    summary = summary_or_none(run.run_dir)
    if summary is not None:
        saved = summary.get("args", {})
        script = summary.get("script", run.start_command[1])
        found = (env_label(saved), method_of(saved, script, custom), saved.get("seed"))
        if found != (run.env, run.method, run.seed):
            return "conflict", f"{run.run_dir} holds {found[0]}/{found[1]}/seed{found[2]}, not {run.name}"
        if summary.get("completed"):
            return "completed", None
    if os.path.isfile(os.path.join(run.run_dir, "checkpoint.pt")):
        return "resume", None
    problem = start_over_problem(run.run_dir)
    if problem:
        return "conflict", problem
    return "start", None


def start_over_problem(run_dir: str):
    """Why a run dir with no checkpoint.pt may not be started over, or None. The sweep clears a dir only where the
    script would lose its run too: one whose summary.json says it is not completed (the script's --resume starts it
    over). A metrics.jsonl or summary.json without a readable summary is a run that nobody can tell apart (a
    completed run whose summary was lost, say): the script refuses to touch it, and so does the sweep. An empty
    metrics.jsonl alone (a run killed as it started) holds nothing to lose."""
    if summary_or_none(run_dir) is not None:
        return None
    paths = {name: os.path.join(run_dir, name) for name in ("metrics.jsonl", "summary.json")}
    found = [
        name
        for name, path in paths.items()
        if os.path.lexists(path) and not (name == "metrics.jsonl" and os.path.isfile(path) and os.path.getsize(path) == 0)
    ]
    if found:
        return (
            f"{run_dir} holds {' and '.join(found)} but no readable summary.json and no checkpoint.pt: a run that "
            "cannot be resumed, and that the sweep does not start over"
        )
    return None


def clear_stale_files(run_dir: str) -> None:
    # With no checkpoint to continue from (or a run started over), what a run left there is of no use.
    for name in STALE_FILES:
        if os.path.exists(os.path.join(run_dir, name)):
            os.remove(os.path.join(run_dir, name))


def lock_run_dir(run_dir: str):
    """The run dir held with the scripts' own lock (an flock on the dir), as an open descriptor to close
    once done with it; None if another process, a run of another sweep say, holds it."""
    fd = os.open(run_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd
    except BlockingIOError:
        os.close(fd)
        return None


def record_command(run: Run) -> None:
    with open(os.path.join(run.run_dir, COMMAND_FILE), "w") as f:
        json.dump({"command": run.start_command}, f)


def worker_env(threads: int) -> dict:
    # Without these, each of N runs would start as many BLAS/OpenMP threads as there are cores.
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[name] = str(threads)
    return env


def log_tail(path: str, lines: int = 3) -> str:
    """The last lines of a run's log that say something, joined: a traceback's last lines, or the
    message inside tyro's box (its borders dropped)."""
    try:
        with open(path, errors="replace") as f:
            text = f.read()[-8000:].replace("\r", "\n")
    except OSError:
        return "(no log)"
    kept = [line.strip(" │╭╮╰╯─\t") for line in text.splitlines()]
    kept = [line for line in kept if line and not line.startswith("# ")]
    return " | ".join(kept[-lines:]) if kept else "(no output)"


def duration(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


def run_pool(todo: list, workers: int, env: dict, total: int, already_done: int) -> int:
    """Run (Run, state) pairs, `workers` at a time; returns the exit code for the sweep."""
    pending, running = deque(todo), {}  # running: process -> [run, state, start time, SIGINTs sent]
    done, failed, interrupted, durations = already_done, 0, 0, []
    interrupts = 0

    def on_signal(signum, frame):
        # Forwarded from the loop below: a child started while the handler ran still gets it.
        nonlocal interrupts
        interrupts += 1
        action = "stopping the runs after their current update" if interrupts == 1 else "stopping the runs now"
        print(f"\nsweep: {action}; run the same command again to continue", flush=True)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    def report(event, run, note=""):
        eta = ""
        if durations and (pending or running):
            eta = f", ETA ~{duration(sum(durations) / len(durations) * (len(pending) + len(running)) / workers)}"
        print(
            f"[{time.strftime('%H:%M:%S')}] {event:<8} {run.name}{note} | {done}/{total} done, "
            f"{len(running)} running, {failed} failed{eta}",
            flush=True,
        )

    def step():
        """Start runs in the free workers, wait a moment, then forward signals and collect finished runs."""
        nonlocal done, failed, interrupted
        while pending and not interrupts and len(running) < workers:
            run, state = pending.popleft()
            try:
                os.makedirs(run.run_dir, exist_ok=True)
                # Under the run dir's lock, and with what it holds now (another sweep may have run it since this
                # one looked): a dir that another process holds is left alone, its files untouched.
                lock = lock_run_dir(run.run_dir)
            except OSError as error:  # a path through a file, a read-only disk
                failed += 1
                report("FAILED", run, f" (cannot make its run dir: {error.strerror or error})")
                continue
            if lock is None:
                failed += 1
                report("FAILED", run, " (its run dir is in use by another process: left as it is)")
                continue
            try:
                summary = summary_or_none(run.run_dir) or {}
                if state == "start" and summary.get("completed"):
                    done += 1
                    report("skipped", run, " (completed meanwhile)")
                    continue
                if state == "start" and os.path.isfile(os.path.join(run.run_dir, "checkpoint.pt")):
                    state = "resume"
                problem = start_over_problem(run.run_dir) if state == "start" else None
                if problem:
                    failed += 1
                    report("FAILED", run, f" ({problem}: left as it is)")
                    continue
                if state in ("start", "changed"):
                    clear_stale_files(run.run_dir)
                    record_command(run)
            finally:
                os.close(lock)  # the run's own process takes the lock from here
            command = run.resume_command if state == "resume" else run.start_command
            with open(run.run_dir + ".log", "a") as log:
                log.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} {state}: {shlex.join(command)}\n")
                log.flush()
                # Its own session: a Ctrl-C at the terminal reaches the sweep alone, which forwards
                # exactly one SIGINT per Ctrl-C (two would stop a run before it saved a checkpoint).
                process = subprocess.Popen(
                    command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
                )
            # On Linux a new session is also a scheduler autogroup of its own, which the sweep's `nice` does
            # not reach: give it the sweep's niceness, so that `nice -n 19 sweep.py` still yields the CPU.
            try:
                with open(f"/proc/{process.pid}/autogroup", "w") as f:
                    f.write(str(os.nice(0)))
            except OSError:  # no autogroups here (another OS, or a kernel without them): nice applies as it is
                pass
            running[process] = [run, state, time.time(), 0]
            report(state, run)
        time.sleep(0.2)
        for process, entry in list(running.items()):
            run, state, started, signals_sent = entry
            if signals_sent < min(interrupts, 2) and process.poll() is None:
                try:
                    process.send_signal(signal.SIGINT)
                except ProcessLookupError:
                    pass
                entry[3] += 1
            if process.poll() is None:
                continue
            del running[process]
            elapsed = time.time() - started
            if process.returncode == 0:
                done += 1
                durations.append(elapsed)
                summary = summary_or_none(run.run_dir) or {}
                report("done", run, f" in {duration(elapsed)}, cumulative reward {summary.get('cumulative_reward')}")
            elif interrupts and process.returncode in (130, -signal.SIGINT):
                # 130: it saved a checkpoint; killed by the second SIGINT: its last periodic one stands.
                interrupted += 1
                report("stopped", run, f" ({log_tail(run.run_dir + '.log', lines=1)})")
            else:
                failed += 1
                report("FAILED", run, f" (exit {process.returncode}: {log_tail(run.run_dir + '.log')}; log {run.run_dir}.log)")

    try:
        while running or (pending and not interrupts):
            step()
    except BaseException:
        # A crash of the sweep itself: the runs still stop cleanly, checkpointed, not orphaned mid-update.
        for process in running:
            process.send_signal(signal.SIGINT)
        raise
    left = len(pending) + interrupted
    print(
        f"sweep: {done}/{total} done, {failed} failed, {left} left"
        + (" (run the same command again to continue)" if left else ""),
        flush=True,
    )
    return 130 if interrupts else (1 if failed else 0)


def split_off_extra(argv: list) -> tuple:
    """(the tool's own arguments, the flags after "--" that go to every run)."""
    if "--" not in argv:
        return argv, []
    return argv[: argv.index("--")], argv[argv.index("--") + 1 :]


def add_grid_arguments(parser: argparse.ArgumentParser, out_help: str) -> None:
    """The flags that define a grid, shared with wandb_sweep.py."""
    parser.add_argument(
        "--script",
        required=True,
        help="ppo_control_lifelong.py, ppo_procgen_lifelong.py, ppo_atari_lifelong.py or ppo_minatar_lifelong.py",
    )
    parser.add_argument(
        "--envs",
        "--games",
        dest="envs",
        required=True,
        help="comma-separated env ids (Atari: game sets or Game+Game lists; MinAtar: Game+Game lists)",
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        default=["adam,trac"],
        help=f"comma-separated names from: {', '.join(METHODS)}; or a custom 'name=--flag value ...' per item",
    )
    parser.add_argument("--seeds", default="1", help="e.g. 1-5 or 1,3,8")
    parser.add_argument("--out", default="runs/sweep", help=out_help)
    for arg, default in METHOD_PARAMETERS.items():
        parser.add_argument(
            "--" + arg.replace("_", "-"),
            type=parameter_type(arg),
            default=default,
            help=f"{{{arg}}} in a method's flags "
            + (f"(default {default})" if default is not None else "(no default: a method that uses it needs it)"),
        )


def parse_grid(args: argparse.Namespace) -> tuple:
    """(script path, envs, methods, custom methods, seeds, method parameters) from add_grid_arguments' flags."""
    parameters = {arg: getattr(args, arg) for arg in METHOD_PARAMETERS}
    script = resolve_script(args.script)
    envs = [env.strip() for env in args.envs.split(",") if env.strip()]
    methods, custom = parse_method_specs(args.methods)
    if not methods:
        fail("--methods gives no method")
    check_parameters(methods, custom, parameters)
    seeds = parse_seeds(args.seeds)
    if not envs:
        fail("--envs gives no env")
    return script, envs, methods, custom, seeds, parameters


def check_parameters(methods: list, custom: dict, parameters: dict) -> None:
    """Every parameter given is positive and finite, and every placeholder of these methods has a value."""
    for arg, value in parameters.items():
        if parameter_type(arg) is float and value is not None and not 0 < value < float("inf"):
            fail(f"--{arg.replace('_', '-')} must be positive, got {value}")
    for method in methods:
        for flag in shlex.split(custom[method] if method in custom else METHODS[method]):
            if placeholder(flag) and parameters[placeholder(flag)] is None:
                fail(f"method {method} needs --{placeholder(flag).replace('_', '-')} (it has no default)")


def writable_folder(path: str, flag: str) -> None:
    """Make the folder `path` (a tool's output) or refuse in one line where it cannot hold files: a file there or on the
    way, a read-only disk. Only an empty folder is made and removed to find out; no file of anyone's is touched."""
    if os.path.exists(path) and not os.path.isdir(path):
        fail(f"{flag} {path} is a file, not a folder")
    try:
        os.makedirs(path, exist_ok=True)
        os.rmdir(tempfile.mkdtemp(prefix=".write-check-", dir=path))
    except OSError as error:
        fail(f"{flag} {path}: cannot write there ({error.strerror or error})")


def main() -> int:
    argv, extra = split_off_extra(sys.argv[1:])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_grid_arguments(parser, out_help="root of the run dirs")
    parser.add_argument("--workers", type=int, default=os.cpu_count(), help="runs at a time (default: the CPU count)")
    parser.add_argument("--threads-per-run", type=int, default=1, help="OMP/MKL threads of each run")
    parser.add_argument("--python", default=sys.executable, help="the interpreter that runs the script")
    parser.add_argument("--dry-run", action="store_true", help="print each run's command and state; run nothing")
    parser.add_argument(
        "--rerun-changed",
        action="store_true",
        help="start over the runs the sweep had started with other flags (otherwise refused)",
    )
    args = parser.parse_args(argv)
    if args.workers < 1 or args.threads_per_run < 1:
        fail("--workers and --threads-per-run must be at least 1")
    script, envs, methods, custom, seeds, parameters = parse_grid(args)
    # Seeds outermost: the first results to come in cover every env and method.
    runs = [
        plan_run(args.python, script, env, method, seed, args.out, extra, custom, parameters)
        for seed in seeds
        for env in envs
        for method in methods
    ]
    if len({run.name for run in runs}) != len(runs):
        fail("two methods of the grid have the same flags; drop one")
    check_script_has_flags(script, methods, custom, parameters)
    states = [(run, *run_state(run, custom)) for run in runs]

    changed = [run.name for run, state, _ in states if state == "changed"]
    if changed and not args.rerun_changed:
        named = ", ".join(changed[:5]) + (f" and {len(changed) - 5} more" if len(changed) > 5 else "")
        fail(
            f"{len(changed)} run(s) of this grid were started with other flags ({named}; see their "
            f"{COMMAND_FILE}): pass --rerun-changed to start them over, or pick another --out"
        )
    if args.dry_run:
        for run, state, problem in states:
            if state == "completed":
                print(f"# skip {run.name}: completed")
            elif state == "conflict":
                print(f"# conflict {run.name}: {problem}")
            else:
                command = run.resume_command if state == "resume" else run.start_command
                print(f"{shlex.join(command)}  # {state}")
        return 0
    todo = [(run, state) for run, state, _ in states if state in ("start", "resume", "changed")]
    if todo:
        writable_folder(args.out, "--out")
    for run, state, problem in states:
        if state == "conflict":
            print(f"error: {problem}; move it away or pick another --out", file=sys.stderr)
    counts = {s: sum(state == s for _, state, _ in states) for s in ("completed", "resume", "start", "conflict", "changed")}
    print(
        f"sweep: {len(runs)} runs: {counts['completed']} completed (skipped), {counts['resume']} to resume, "
        f"{counts['start'] + counts['changed']} to start, {counts['conflict']} in conflict"
        + (f"; {min(args.workers, len(todo))} at a time, output in <run dir>.log" if todo else ""),
        flush=True,
    )
    code = run_pool(todo, args.workers, worker_env(args.threads_per_run), len(runs), counts["completed"])
    return code or (1 if counts["conflict"] else 0)


if __name__ == "__main__":
    sys.exit(main())
