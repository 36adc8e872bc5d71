"""Write a Weights & Biases grid sweep for the same grid as sweep.py, to share it between machines.

    python experiments/wandb_sweep.py --script ppo_control_lifelong.py --envs CartPole-v1,Acrobot-v1 \\
        --methods adam,trac,crelu --seeds 1-5 --out runs/sweep --config sweep.yaml -- --num-tasks 10
    wandb sweep sweep.yaml                 # once; prints the sweep id
    wandb agent <entity>/<project>/<id>    # on each machine, from the repo root

Each grid point runs experiments/wandb_run.py, which translates the method to the script's flags
with sweep.py's table, writes the run dir <out>/<env>/<method>/seed<k> and tracks the run to W&B.
The agent starts the program with `python` from PATH (the ${interpreter} macro): activate the
environment first, or pass --interpreter /path/to/python.
"""

import argparse
import json
import os
import shlex
import sys

from sweep import REPO_ROOT, add_grid_arguments, check_script_has_flags, fail, parse_grid, plan_run, split_off_extra, suite_of

PROGRAM = "experiments/wandb_run.py"
HEADER = "# written by: python experiments/wandb_sweep.py"  # the first line of every config this tool writes


def check_config_path(path: str) -> None:
    """Refuse, in one line, a --config that is a folder, or a file that this tool did not write (a run's summary.json,
    say): it is never written over."""
    if os.path.isdir(path):
        fail(f"--config {path} is a folder: name the file to write")
    if os.path.lexists(path):
        try:
            with open(path, "rb") as f:
                first = f.read(len(HEADER))
        except OSError as error:
            fail(f"--config {path}: cannot read it ({error.strerror or error})")
        if first != HEADER.encode():
            fail(f"--config {path} exists and was not written by wandb_sweep.py: it is left as it is; name a new file")


def sweep_config(script, envs, methods, custom, seeds, out, parameters, extra, project, entity, name, interpreter) -> dict:
    parameters = {
        "script": {"value": script},
        "env": {"values": envs},
        "method": {"values": methods},
        "seed": {"values": seeds},
        "out": {"value": out},
        # A parameter without a default that no method of the grid uses stays out (the agent would pass "None").
        **{arg.replace("_", "-"): {"value": value} for arg, value in parameters.items() if value is not None},
        "extra": {"value": shlex.join(extra)},
        "project": {"value": project},
    }
    if custom:
        parameters["define"] = {"value": json.dumps(custom)}
    if entity:
        parameters["entity"] = {"value": entity}
    config = {"program": PROGRAM, "method": "grid", "name": name, "project": project}
    if entity:
        config["entity"] = entity
    config["command"] = ["${env}", interpreter, "${program}", "${args}"]
    config["parameters"] = parameters
    return config


def to_yaml(config: dict) -> str:
    # Scalars as JSON strings and numbers, which YAML reads as they are: no YAML library needed.
    lines = []
    for key, value in config.items():
        if key == "command":
            lines += ["command:", *(f"  - {json.dumps(part)}" for part in value)]
        elif key == "parameters":
            lines.append("parameters:")
            for name, spec in value.items():
                ((kind, setting),) = spec.items()
                text = "[" + ", ".join(map(json.dumps, setting)) + "]" if kind == "values" else json.dumps(setting)
                lines += [f"  {name}:", f"    {kind}: {text}"]
        else:
            lines.append(f"{key}: {json.dumps(value)}")
    return "\n".join(lines) + "\n"


def main() -> int:
    argv, extra = split_off_extra(sys.argv[1:])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_grid_arguments(parser, out_help="root of the run dirs on each machine (relative: to the repo root)")
    parser.add_argument("--project", default="trac-lifelong", help="the W&B project")
    parser.add_argument("--entity", default=None, help="the W&B entity (team)")
    parser.add_argument("--name", default=None, help="the sweep's name (default: script, envs and methods)")
    parser.add_argument(
        "--interpreter", default="${interpreter}", help="python for the agent to use (default: python on PATH)"
    )
    parser.add_argument("--config", default="sweep.yaml", help="the file to write")
    args = parser.parse_args(argv)
    script, envs, methods, custom, seeds, parameters = parse_grid(args)
    check_script_has_flags(script, methods, custom, parameters)
    check_config_path(args.config)
    names = {
        plan_run("python", script, env, method, 1, args.out, extra, custom, parameters).name
        for env in envs
        for method in methods
    }
    if len(names) != len(envs) * len(methods):
        fail("two methods of the grid have the same flags; drop one")
    name = args.name or f"{suite_of(script)}: {','.join(envs)} x {','.join(methods)}"
    config = sweep_config(
        args.script,
        envs,
        methods,
        custom,
        seeds,
        args.out,
        parameters,
        extra,
        args.project,
        args.entity,
        name,
        args.interpreter,
    )
    try:
        with open(args.config, "w") as f:
            f.write(f"{HEADER} {shlex.join(sys.argv[1:])}\n" + to_yaml(config))
    except OSError as error:  # a folder on the way that is a file or cannot be written
        fail(f"--config {args.config}: cannot write it ({error.strerror or error})")
    runs = len(envs) * len(methods) * len(seeds)
    print(
        f"wrote {args.config}: {runs} runs. Next: wandb sweep {args.config}; then, on each machine, "
        f"from the repo root ({REPO_ROOT}): wandb agent <sweep id>"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
