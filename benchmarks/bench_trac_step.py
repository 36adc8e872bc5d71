"""Time one optimizer step: torch Adam, our TRAC(Adam), and the reference package trac-optimizer 0.0.2.

    pip install -r benchmarks/requirements.txt   # the reference package, for comparison only
    python benchmarks/bench_trac_step.py [--device cuda] [--processes 5] [--steps 50] [--rounds 15] [--cold-cache]
        [--models "control,MLP,IMPALA CNN,MLP 25M"]

Only step() is timed: gradients come from a small bank of random ones, so forward and backward
passes (the same for every optimizer) do not dilute the ratios. The bank rotates through
antithetic pairs because a drifting gradient drives the reference package into NaN after a few
hundred steps (its float32 erfi overflows). Rounds interleave the optimizers and each one's
fastest round is reported (timeit's convention: slower rounds measure the machine's other load).
"Adam" is torch's default (single-tensor on CPU, foreach on CUDA); "Adam foreach" and "Adam fused"
force those kernels (fused is what the control script uses), and each is compared with TRAC wrapping
that same Adam. The models: the control script's agent (two 3 x 128 MLPs, LunarLander's sizes), a
216k-parameter MLP and the Atari script's IMPALA CNN.

Where a process's buffers land moves a step's time by up to 30% on a small VM, differently for
each optimizer, so one process is one draw. The measurement runs in --processes fresh processes,
one after another; the table gives the median of their ratios and, in brackets, the range.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch
import torch.nn as nn

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from trac import TRAC  # noqa: E402


def control_agent():
    """ppo_control_lifelong.py's networks for LunarLander-v3: policy and value MLPs, 3 x 128 each."""

    def mlp(out_dim):
        layers, width = [], 8
        for _ in range(3):
            layers += [nn.Linear(width, 128), nn.LeakyReLU(0.1)]
            width = 128
        return nn.Sequential(*layers, nn.Linear(width, out_dim))

    return nn.ModuleList([mlp(4), mlp(1)])


def mlp_216k():
    return nn.Sequential(
        nn.Linear(64, 256),
        nn.ReLU(),
        nn.Linear(256, 256),
        nn.ReLU(),
        nn.Linear(256, 256),
        nn.ReLU(),
        nn.Linear(256, 256),
        nn.ReLU(),
        nn.Linear(256, 10),
    )


def mlp_25m():
    """A 25M-parameter MLP: the size where a GPU step is bound by memory traffic, not launches."""
    return nn.Sequential(
        nn.Linear(1024, 2560),
        nn.ReLU(),
        nn.Linear(2560, 2560),
        nn.ReLU(),
        nn.Linear(2560, 2560),
        nn.ReLU(),
        nn.Linear(2560, 2560),
        nn.ReLU(),
        nn.Linear(2560, 1024),
    )


def impala_cnn_84():
    """The Atari script's IMPALA CNN trunk plus heads (4x84x84 input), about 1.07M parameters."""

    def residual(channels):
        return nn.Sequential(
            nn.ReLU(), nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(), nn.Conv2d(channels, channels, 3, padding=1)
        )

    layers, in_channels = [], 4
    for channels in (16, 32, 32):
        layers += [
            nn.Conv2d(in_channels, channels, 3, padding=1),
            nn.MaxPool2d(3, 2, padding=1),
            residual(channels),
            residual(channels),
        ]
        in_channels = channels
    layers += [nn.ReLU(), nn.Flatten(), nn.Linear(32 * 11 * 11, 256), nn.ReLU(), nn.Linear(256, 19)]
    return nn.Sequential(*layers)


# torch's default Adam, then the kernels forced; each is timed bare and inside TRAC.
ADAM_KERNELS = {"": {}, "foreach": {"foreach": True}, "fused": {"fused": True}}
VARIANTS = [f"{name}_{kernel}" if kernel else name for kernel in ADAM_KERNELS for name in ("adam", "trac")]
MODELS = {"control": control_agent, "MLP": mlp_216k, "IMPALA CNN": impala_cnn_84, "MLP 25M": mlp_25m}
DEFAULT_MODELS = "control,MLP,IMPALA CNN"


def make_optimizers(build_model, device, log_dir):
    torch.manual_seed(0)
    template = build_model().to(device)
    models = {name: build_model().to(device) for name in VARIANTS + ["reference"]}
    gradient_bank = []
    for _ in range(4):  # antithetic pairs keep the drift, and with it the reference's erfi, bounded
        grads = [torch.randn_like(p) * 1e-2 for p in template.parameters()]
        gradient_bank += [grads, [-g for g in grads]]
    for model in models.values():
        model.load_state_dict(template.state_dict())
    optimizers = {}
    for kernel, options in ADAM_KERNELS.items():
        suffix = f"_{kernel}" if kernel else ""
        optimizers["adam" + suffix] = torch.optim.Adam(models["adam" + suffix].parameters(), lr=1e-3, **options)
        optimizers["trac" + suffix] = TRAC(torch.optim.Adam(models["trac" + suffix].parameters(), lr=1e-3, **options))
    try:
        from trac_optimizer import start_trac
    except ImportError:
        print("note: trac-optimizer not installed (pip install -r benchmarks/requirements.txt); skipping it", file=sys.stderr)
    else:
        reference_cls = start_trac(os.path.join(log_dir, "trac_reference.log"), torch.optim.Adam)
        optimizers["reference"] = reference_cls(models["reference"].parameters(), lr=1e-3)
    n_params = sum(p.numel() for p in template.parameters())
    params = {key: list(models[key].parameters()) for key in optimizers}
    return optimizers, params, gradient_bank, n_params


def time_steps(optimizer, params, gradient_bank, steps, device, scratch=None):
    """Mean seconds per step(). With `scratch`, a pass over it between steps (untimed) evicts the
    caches, as a training step's forward and backward passes would."""
    total = 0.0
    for step in range(steps):
        for p, g in zip(params, gradient_bank[step % len(gradient_bank)]):
            p.grad = g
        if scratch is not None:
            scratch.add_(1.0)
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        optimizer.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        total += time.perf_counter() - start
    return total / steps


def measure(args):
    """One process's draw: {model: (n_params, {optimizer: ms per step})}."""
    device = torch.device(args.device)
    scratch = torch.zeros(64 * 2**20, device=device) if args.cold_cache else None
    results = {}
    with tempfile.TemporaryDirectory() as log_dir:
        for name in args.models.split(","):
            build_model = MODELS[name]
            optimizers, params, gradient_bank, n_params = make_optimizers(build_model, device, log_dir)
            for key, optimizer in optimizers.items():  # warm-up: allocations, lazy state
                time_steps(optimizer, params[key], gradient_bank, 10, device)
            rounds = {key: [] for key in optimizers}
            for _ in range(args.rounds):
                for key, optimizer in optimizers.items():
                    rounds[key].append(time_steps(optimizer, params[key], gradient_bank, args.steps, device, scratch))
            results[name] = (n_params, {key: 1e3 * min(times) for key, times in rounds.items()})
    return results


def run_in_fresh_process(args):
    command = [
        sys.executable,
        os.path.abspath(__file__),
        "--device",
        args.device,
        "--steps",
        str(args.steps),
        "--rounds",
        str(args.rounds),
        "--models",
        args.models,
        "--one-process",
    ] + (["--cold-cache"] if args.cold_cache else [])
    done = subprocess.run(command, check=True, stdout=subprocess.PIPE, text=True)
    return json.loads(done.stdout.splitlines()[-1])


def spread(values, digits=2, unit=""):
    """median [min-max] of one column over the processes."""
    if len(values) == 1:
        return f"{values[0]:.{digits}f}{unit}"
    return f"{statistics.median(values):.{digits}f}{unit} [{min(values):.{digits}f}-{max(values):.{digits}f}]"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--processes", type=int, default=5, help="fresh processes, one draw each")
    parser.add_argument("--steps", type=int, default=50, help="steps per optimizer per round")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument(
        "--cold-cache", action="store_true", help="evict the caches between steps (256 MiB pass, untimed), as training does"
    )
    parser.add_argument("--models", default=DEFAULT_MODELS, help=f"comma-separated, from: {', '.join(MODELS)}")
    parser.add_argument("--one-process", action="store_true", help=argparse.SUPPRESS)  # a worker's draw, as JSON
    args = parser.parse_args()
    unknown = [name for name in args.models.split(",") if name not in MODELS]
    if unknown:
        parser.error(f"--models: unknown {', '.join(unknown)}; choose from {', '.join(MODELS)}")
    for flag in ("processes", "steps", "rounds"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag} must be at least 1, got {getattr(args, flag)}")
    try:
        device = torch.device(args.device)
    except RuntimeError as error:
        parser.error(f"--device: {error}")
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda, but torch sees no CUDA device")
    if args.one_process:
        print(json.dumps(measure(args)))
        return

    print(
        f"device={args.device} torch={torch.__version__} threads={torch.get_num_threads()} processes={args.processes} "
        f"steps={args.steps} rounds={args.rounds} cold_cache={args.cold_cache}",
        flush=True,
    )
    draws = []
    for index in range(args.processes):
        draws.append(run_in_fresh_process(args))
        print(
            f"process {index + 1}/{args.processes}: "
            + ", ".join(
                f"{model} TRAC/Adam {ms['trac'] / ms['adam']:.2f}x, foreach {ms['trac_foreach'] / ms['adam_foreach']:.2f}x, "
                f"fused {ms['trac_fused'] / ms['adam_fused']:.2f}x"
                for model, (_, ms) in draws[-1].items()
            ),
            flush=True,
        )
    print(
        "| model | params | Adam (ms) | TRAC(Adam) (ms) | TRAC / Adam | Adam foreach (ms) "
        "| TRAC(Adam foreach) (ms) | TRAC / Adam, foreach | Adam fused (ms) | TRAC(Adam fused) (ms) "
        "| TRAC / Adam, fused | reference (ms) | reference / TRAC |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for model, (n_params, _) in draws[0].items():
        ms = [draw[model][1] for draw in draws]

        def time_of(key):
            return spread([m[key] for m in ms], 3)

        def ratio(top, bottom):
            return spread([m[top] / m[bottom] for m in ms], unit="x")

        reference = f"{time_of('reference')} | {ratio('reference', 'trac')}" if "reference" in ms[0] else "- | -"
        pairs = " | ".join(
            f"{time_of('adam' + suffix)} | {time_of('trac' + suffix)} | {ratio('trac' + suffix, 'adam' + suffix)}"
            for suffix in ("", "_foreach", "_fused")
        )
        print(f"| {model} | {n_params:,} | {pairs} | {reference} |")


if __name__ == "__main__":
    main()
