"""Lifelong PPO on Atari: each task is a different game with the same number of actions.

The games run one after the other (cycling when --num-tasks exceeds the list), --steps-per-task
environment steps each, through ale-py's C++ vector environment, with the official code's setup by
default: one 210x160 RGB frame per observation, frame skip 4 without max-pooling, sticky actions
(0.25), no noop or fire resets, the minimal action set, raw rewards (switching games shifts the
reward scale too, which the paper counts as part of the shift) and gamma 0.999; its PPO as in the
Procgen script (single Linear heads with orthogonal init, advantages normalized over the batch,
plain Adam eps 1e-5 and torch's default inside TRAC, a fresh Adam after a warm start). Two choices
of the official code are not kept: it feeds raw 0-255 pixels (here /255) and resets the game at
every rollout (here episodes run to their end). --preprocessing deepmind gives the standard
84x84 gray 4-frame stack instead.

    python ppo_atari_lifelong.py --games atari6 --optimizer trac
    python ppo_atari_lifelong.py --games Qbert,SpaceInvaders --num-tasks 4 --steps-per-task 1000000
    python ppo_atari_lifelong.py --resume runs/<run name>

A resumed run restores the model, the optimizer, the RNGs and the accumulators, but not the
emulators' state: the envs start fresh episodes at the current game.
"""

import contextlib
import dataclasses
import difflib
import functools
import io
import json
import math
import os
import random
import signal
import sys
import time
from dataclasses import dataclass
from typing import Literal, Optional

import ale_py
import numpy as np
import torch
import torch.nn as nn
import tyro
from ale_py import roms
from ale_py.vector_env import AtariVectorEnv
from gymnasium.vector import AutoresetMode

from trac import TRAC

GAME_SETS = {
    "atari6": ["BasicMath", "Qbert", "SpaceInvaders", "UpNDown", "Galaxian", "Bowling", "DemonAttack", "NameThisGame"],
    "atari9": ["LostLuggage", "VideoPinball", "BeamRider", "Asterix", "Enduro", "CrazyClimber", "MsPacman", "Koolaid"],
}
# ale-py's AtariVectorEnv settings of each --preprocessing.
PREPROCESSING = {
    "official": dict(img_height=210, img_width=160, grayscale=False, stack_num=1, frameskip=4, maxpool=False,
                     noop_max=0, use_fire_reset=False, repeat_action_probability=0.25),
    "deepmind": dict(img_height=84, img_width=84, grayscale=True, stack_num=4, frameskip=4, maxpool=True,
                     noop_max=30, use_fire_reset=True, repeat_action_probability=0.0),
}


@dataclass
class Args:
    # Experiment
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the default run dir)"""
    seed: int = 1
    """seed of the experiment: networks, sampling, environments and the task schedule"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """use CUDA when present (falls back to CPU with a notice)"""
    track: bool = False
    """log every update to Weights & Biases too (the run dir's files are always written)"""
    wandb_project_name: str = "trac-lifelong"
    """the Weights & Biases project"""
    wandb_entity: Optional[str] = None
    """the Weights & Biases entity (team)"""

    # Lifelong schedule
    games: str = "atari6"
    """the games in order: atari6, atari9, or a comma-separated list of ale-py games (Qbert,SpaceInvaders) with one action count"""
    num_tasks: int = 0
    """the number of tasks (pieces of the lifelong schedule); 0: one per game in --games"""
    steps_per_task: int = 4_000_000
    """environment steps per task (all envs together); a remainder smaller than one batch is not played"""
    preprocessing: Literal["official", "deepmind"] = "official"
    """official: one 210x160 RGB frame, skip 4 without max-pool, sticky actions 0.25; deepmind: 84x84 gray x 4, max-pool, noop and fire resets"""
    max_episode_frames: int = 108_000
    """episodes are truncated after this many emulator frames (108000: 30 minutes of play, the ALE default)"""
    env_threads: int = 0
    """worker threads of the ale-py vector environment; 0 means min(num_envs, CPU count)"""

    # Optimizer
    optimizer: Literal["adam", "trac"] = "trac"
    """adam: Adam alone; trac: TRAC wrapping the same Adam"""
    learning_rate: float = 1e-3
    """Adam's learning rate (constant: a lifelong run has no end to anneal towards)"""
    adam_eps: float = 1e-5
    """Adam's epsilon"""
    trac_adam_eps: float = 1e-8
    """the epsilon of the Adam inside TRAC (the official code: torch's default)"""
    warmstart_steps: int = 0
    """with trac: plain Adam for this many env steps (rounded up to updates), then TRAC from the weights reached"""
    warmstart_fresh_adam: bool = True
    """at the end of a warm start, TRAC wraps a fresh Adam (the official code); off: the warm-started one"""

    # PPO
    num_envs: int = 8
    """parallel environments"""
    num_steps: int = 250
    """steps per env per rollout; a batch is num_envs * num_steps steps (2000 in the paper)"""
    num_minibatches: int = 8
    """minibatches per epoch (batch 2000 / 8 = 250, the paper's minibatch)"""
    update_epochs: int = 3
    """epochs over each batch"""
    gamma: float = 0.999
    """discount factor"""
    gae_lambda: float = 0.95
    """lambda of generalized advantage estimation"""
    reward_processing: Literal["raw", "sign", "normalize"] = "raw"
    """the rewards PPO learns from: raw (the official code), their sign, or normalized as the Procgen script's"""
    clip_coef: float = 0.2
    """PPO's ratio clip (also the value clip with --clip-vloss)"""
    clip_vloss: bool = True
    """use PPO's clipped value loss"""
    norm_adv: bool = True
    """normalize advantages over each update's batch"""
    ent_coef: float = 0.01
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """global gradient norm clip; 0 disables clipping"""

    # Run bookkeeping
    run_dir: Optional[str] = None
    """where metrics.jsonl, summary.json and checkpoint.pt go; default runs/<run name>"""
    checkpoint_every: int = 100
    """save a checkpoint (and summary.json) every N updates; 0: only when stopped early"""
    resume: Optional[str] = None
    """continue the run in this run dir with its own flags (only --cuda, --track, the W&B names and --checkpoint-every may change)"""


def to_rom_id(game: str) -> str:
    # ale-py names ROMs in snake_case ("UpNDown" -> "up_n_down"); comparing with the underscores
    # dropped also accepts snake_case input and ROM ids with digits such as "tic_tac_toe_3d".
    rom_by_key = {rom_id.replace("_", ""): rom_id for rom_id in roms.get_all_rom_ids()}
    return rom_by_key.get(game.replace("_", "").lower())


def parse_games(spec: str) -> list:
    if spec in GAME_SETS:
        return list(GAME_SETS[spec])
    return [name.strip() for name in spec.split(",") if name.strip()]


def minimal_action_count(rom_id: str) -> int:
    # One emulator, no threads: cheaper than building a vector env just to read the action count.
    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Warning)  # no start-up banner on stderr
    ale = ale_py.ALEInterface()
    ale.loadROM(str(roms.get_rom_path(rom_id)))
    return len(ale.getMinimalActionSet())


def game_name(rom_id: str) -> str:
    """The CamelCase name of an ale-py ROM id: "up_n_down" -> "UpNDown"."""
    return "".join(part.capitalize() for part in rom_id.split("_"))


@functools.lru_cache
def resolve_games(spec: str) -> tuple:
    """The games as (CamelCase name, rom id) pairs and their common action count; refuses unknown
    games and games of different action counts."""
    names = parse_games(spec)
    if not names:
        refuse(f"--games {spec!r} names no game")
    games = []
    for name in names:
        rom_id = to_rom_id(name)
        if rom_id is None:
            known = [game_name(r) for r in roms.get_all_rom_ids()]
            close = difflib.get_close_matches(name, known, n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            refuse(f"unknown game {name!r}: not an ale-py ROM{hint}")
        games.append((game_name(rom_id), rom_id))
    counts = {name: minimal_action_count(rom_id) for name, rom_id in dict(games).items()}
    if len(set(counts.values())) > 1:
        listed = ", ".join(f"{name}={count}" for name, count in counts.items())
        refuse(f"the games differ in action count ({listed}); one policy head needs one count")
    return tuple(games), next(iter(counts.values()))


def observation_shape(args: Args) -> tuple:
    """One observation as AtariVectorEnv gives it: (stack, height, width), plus 3 colours unless gray."""
    settings = PREPROCESSING[args.preprocessing]
    shape = (settings["stack_num"], settings["img_height"], settings["img_width"])
    return shape if settings["grayscale"] else shape + (3,)


def validate_args(args: Args) -> None:
    """Refuse, in one line, flags that cannot make a run; nothing has started yet."""
    for name in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "steps_per_task", "max_episode_frames"):
        if getattr(args, name) <= 0:
            refuse(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("num_tasks", "warmstart_steps", "checkpoint_every", "env_threads", "max_grad_norm", "ent_coef", "vf_coef"):
        if getattr(args, name) < 0:
            refuse(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    for name in ("learning_rate", "adam_eps", "trac_adam_eps", "clip_coef"):
        if not getattr(args, name) > 0:
            refuse(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("gamma", "gae_lambda"):
        if not 0 <= getattr(args, name) <= 1:
            refuse(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches:
        refuse(f"the batch (num_envs * num_steps = {batch_size}) is not divisible by --num-minibatches {args.num_minibatches}")
    if args.steps_per_task < batch_size:
        refuse(f"--steps-per-task {args.steps_per_task} is smaller than one update's batch ({batch_size} steps)")
    if args.warmstart_steps and args.optimizer != "trac":
        refuse("--warmstart-steps needs --optimizer trac (it is the Adam phase before TRAC)")
    games, _ = resolve_games(args.games)
    num_tasks = args.num_tasks or len(games)
    if args.warmstart_steps >= num_tasks * (args.steps_per_task // batch_size) * batch_size:
        refuse(f"--warmstart-steps {args.warmstart_steps} leaves no update for TRAC")
    # An emulator with its frame buffers holds about 2.2 MiB; the rollout keeps uint8 observations,
    # and a minibatch's forward and backward passes hold about 100 floats per input value.
    frame = math.prod(observation_shape(args))
    refuse_unless_it_fits(args, args.num_envs * 4 * 2**20,
                          batch_size * frame + batch_size // args.num_minibatches * frame * 400,
                          f"--num-envs {args.num_envs} x --num-steps {args.num_steps}")


def make_envs(rom_id: str, args: Args, seed_rng: np.random.Generator):
    # SAME_STEP autoreset: a done step carries the finished episode's last reward and already the next
    # episode's first observation, so every transition is a real one (NEXT_STEP would interleave reset
    # steps that must be masked out). reward_clipping=False: the raw score is reported; the script
    # processes what it learns from. batch_size 0 (= num_envs) puts env i in row i whatever thread
    # finishes first: determinism.
    envs = AtariVectorEnv(
        rom_id,
        args.num_envs,
        num_threads=args.env_threads,
        autoreset_mode=AutoresetMode.SAME_STEP,
        reward_clipping=False,
        max_num_frames_per_episode=args.max_episode_frames,
        **PREPROCESSING[args.preprocessing],
    )
    # Fresh seeds from a checkpointed generator: a resumed run starts new episodes, not replays.
    obs, _ = envs.reset(seed=seed_rng.integers(0, 2**31 - 1, size=args.num_envs))
    return envs, obs


class RewardNormalizer:
    """The official code's VecNormalize(ob=False) reward filter: each env keeps a running
    0.99-discounted return (zeroed at its episode's end); the running variance of those returns,
    over all envs and steps, scales the rewards, which are clipped to +-10."""

    def __init__(self, num_envs: int, gamma: float = 0.99, clip: float = 10.0, epsilon: float = 1e-8):
        self.returns = np.zeros(num_envs)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4
        self.gamma, self.clip, self.epsilon = gamma, clip, epsilon

    def __call__(self, rewards: np.ndarray, dones: np.ndarray) -> np.ndarray:
        self.returns = self.returns * self.gamma + rewards
        # Chan et al.'s parallel update of the running mean and variance with this step's returns.
        batch_mean, batch_var, batch_count = self.returns.mean(), self.returns.var(), len(self.returns)
        delta, total = batch_mean - self.mean, self.count + batch_count
        self.var = (self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total) / total
        self.mean, self.count = self.mean + delta * batch_count / total, total
        normalized = np.clip(rewards / np.sqrt(self.var + self.epsilon), -self.clip, self.clip)
        self.returns[dones] = 0.0
        return normalized

    def state(self) -> dict:
        return {"mean": float(self.mean), "var": float(self.var), "count": float(self.count)}

    def load(self, state: dict) -> None:
        self.mean, self.var, self.count = state["mean"], state["var"], state["count"]


def xavier_init(layer: nn.Module) -> nn.Module:
    nn.init.xavier_uniform_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def orthogonal_init(layer: nn.Module, gain: float) -> nn.Module:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class ResidualBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv0 = xavier_init(nn.Conv2d(channels, channels, kernel_size=3, padding=1))
        self.conv1 = xavier_init(nn.Conv2d(channels, channels, kernel_size=3, padding=1))

    def forward(self, x):
        return x + self.conv1(torch.relu(self.conv0(torch.relu(x))))


class ConvSequence(nn.Module):
    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = xavier_init(nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1))
        self.pool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.res0 = ResidualBlock(out_channels)
        self.res1 = ResidualBlock(out_channels)

    def forward(self, x):
        return self.res1(self.res0(self.pool(self.conv(x))))


class Agent(nn.Module):
    """IMPALA CNN (channels 16, 32, 32; Xavier init) with one Linear each for the policy and value
    heads (orthogonal init, gains 0.01 and 1). Input: uint8 observations of `obs_shape`, (stack, H, W)
    gray or (stack, H, W, 3) colour; the first fully connected layer follows their size."""

    def __init__(self, obs_shape: tuple, num_actions: int):
        super().__init__()
        channels = obs_shape[0] * (obs_shape[3] if len(obs_shape) == 4 else 1)
        height, width = obs_shape[1], obs_shape[2]
        blocks = []
        for out_channels in (16, 32, 32):
            blocks.append(ConvSequence(channels, out_channels))
            channels = out_channels
            height, width = (height + 1) // 2, (width + 1) // 2  # the pool's padding keeps the edge rows
        self.network = nn.Sequential(
            *blocks,
            nn.ReLU(),
            nn.Flatten(),
            xavier_init(nn.Linear(channels * height * width, 256)),
            nn.ReLU(),
        )
        self.actor = orthogonal_init(nn.Linear(256, num_actions), gain=0.01)
        self.critic = orthogonal_init(nn.Linear(256, 1), gain=1.0)

    def features(self, obs):
        if obs.dim() == 5:  # (N, stack, H, W, colour) -> (N, stack * colour, H, W)
            obs = obs.permute(0, 1, 4, 2, 3).flatten(1, 2)
        return self.network(obs.float() / 255.0)

    def get_value(self, obs):
        return self.critic(self.features(obs)).squeeze(1)

    def get_action_and_value(self, obs, action=None):
        hidden = self.features(obs)
        log_probs = torch.log_softmax(self.actor(hidden), dim=1)
        if action is None:
            action = torch.multinomial(log_probs.exp(), 1).squeeze(1)
        log_prob = log_probs.gather(1, action.unsqueeze(1)).squeeze(1)
        entropy = -(log_probs.exp() * log_probs).sum(1)
        return action, log_prob, entropy, self.critic(hidden).squeeze(1)


# ==================================================================================================
# Run bookkeeping: run dir, metrics, checkpoint, resume, signals, summary, W&B. This section is
# byte-identical in the three lifelong scripts (tests/test_bookkeeping.py checks it), so a fix made
# here is made everywhere. The script above it defines Args and validate_args(args), which calls
# refuse() on bad flags.
# ==================================================================================================

SCRIPT = os.path.basename(__file__)
CHECKPOINT_FORMAT = 2  # raised whenever a checkpoint's contents change; other formats are refused
RUN_FILES = ("metrics.jsonl", "summary.json", "checkpoint.pt")
# The flags that --resume may change: how the run is watched, not what it computes.
SAFE_TO_CHANGE_ON_RESUME = ("cuda", "track", "wandb_project_name", "wandb_entity", "checkpoint_every")


def refuse(message: str) -> None:
    """Stop before any work starts: one line on stderr, exit code 2."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def refuse_unless_it_fits(args, host_bytes: float, device_bytes: float, what: str) -> None:
    """Refuse sizes whose estimated memory exceeds what is free: device_bytes live on the GPU
    when the run uses one, in host memory otherwise."""
    use_cuda = args.cuda and torch.cuda.is_available()
    needs = {"GPU": device_bytes, "host": host_bytes} if use_cuda else {"host": host_bytes + device_bytes}
    free = {"GPU": torch.cuda.mem_get_info()[0] if use_cuda else 0}
    try:
        with open("/proc/meminfo") as f:
            free["host"] = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):  # not Linux: no estimate to compare with
        free["host"] = float("inf")
    for memory, needed in needs.items():
        if needed > free[memory]:
            refuse(f"{what} needs about {needed / 2**30:.1f} GiB of {memory} memory, and "
                   f"{free[memory] / 2**30:.1f} GiB is free")


def flags_given(argv: list) -> set:
    """The Args fields the command line names: --num-tasks 3, --num-tasks=3, --no-cuda (cuda)."""
    names = set()
    for token in argv:
        if token.startswith("--"):
            name = token[2:].split("=", 1)[0].replace("-", "_")
            names.add(name[3:] if name.startswith("no_") and not hasattr(Args, name) else name)
    return names


def read_checkpoint(run_dir: str):
    """The run dir's checkpoint, None if it has none yet; refuses one that is damaged or foreign."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.exists(path):
        return None
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # a torn write, garbage, or a file that unpickles to code: all refused
        refuse(f"{path} cannot be read ({type(error).__name__}): it is damaged or not a checkpoint")
    if not isinstance(checkpoint, dict) or "script" not in checkpoint:
        refuse(f"{path} is not a checkpoint of these scripts")
    if checkpoint["script"] != SCRIPT:
        refuse(f"{path} is a checkpoint of {checkpoint['script']}; resume it with that script")
    if checkpoint.get("format") != CHECKPOINT_FORMAT:
        refuse(f"{path} was written by another version of {SCRIPT} (format {checkpoint.get('format')}, this "
               f"one reads {CHECKPOINT_FORMAT}); start the run over in a new --run-dir")
    return checkpoint


def metrics_to_keep(run_dir: str, last_update: int) -> list:
    """metrics.jsonl's lines 1..last_update; a hard kill may have left later ones (recomputed on resume)."""
    kept = []
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for line in f:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                break  # a line torn by a kill: the last one
            if row.get("update") != len(kept) + 1 or len(kept) == last_update:
                break
            kept.append(line if line.endswith("\n") else line + "\n")
    if len(kept) < last_update:
        refuse(f"{run_dir}/metrics.jsonl has updates 1-{len(kept)} only, and the checkpoint is at update "
               f"{last_update}: the run's metrics were lost; start it over in a new --run-dir")
    return kept


def check_args(args) -> None:
    for field in dataclasses.fields(args):
        value = getattr(args, field.name)
        if isinstance(value, float) and not math.isfinite(value):
            refuse(f"--{field.name.replace('_', '-')} must be a finite number, got {value}")
    validate_args(args)


def parse_flags():
    """tyro.cli(Args), with tyro's boxed error message turned into one refusal line."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(Args)
    except SystemExit as exit:
        if not exit.code:  # --help
            sys.stderr.write(captured.getvalue())
            raise
        lines = [line.strip(" │╭╮╰╯─\t") for line in captured.getvalue().splitlines()]
        lines = [line for line in lines if line and not line.startswith("For full helptext")]
        refuse(" ".join(lines[1:] or lines or ["the flags could not be parsed"]) + " (see --help)")


def parse_cli():
    """(args, checkpoint, kept metrics lines): the command line, or for --resume the run's own args
    with the flags that may change, after every check that can refuse the run."""
    args = parse_flags()
    if args.resume is None:
        check_args(args)
        if args.run_dir is not None and any(os.path.exists(os.path.join(args.run_dir, f)) for f in RUN_FILES):
            refuse(f"{args.run_dir} already holds a run; continue it with --resume {args.run_dir} "
                   "or pick another --run-dir")
        return args, None, []
    run_dir = args.resume
    checkpoint = read_checkpoint(run_dir) if os.path.isdir(run_dir) else None
    if checkpoint is not None:
        saved = checkpoint["args"]
    else:
        try:
            with open(os.path.join(run_dir, "summary.json")) as f:
                saved = json.load(f)["args"]
        except (OSError, ValueError, KeyError, TypeError):
            refuse(f"--resume {run_dir}: no run of {SCRIPT} there (no checkpoint.pt, no readable summary.json)")
    if set(saved) != {field.name for field in dataclasses.fields(Args)}:
        refuse(f"--resume {run_dir}: the run was started by another version of {SCRIPT}; start it over")
    given = flags_given(sys.argv[1:]) - {"resume"}
    if "run_dir" in given and os.path.realpath(args.run_dir) != os.path.realpath(run_dir):
        refuse(f"--run-dir {args.run_dir} is not the --resume dir: a run continues in its own dir")
    for name in sorted(given - set(SAFE_TO_CHANGE_ON_RESUME) - {"run_dir"}):
        if getattr(args, name, saved.get(name)) != saved.get(name):
            refuse(f"--{name.replace('_', '-')} cannot change on --resume (the run has {saved.get(name)!r}); "
                   f"only {', '.join('--' + n.replace('_', '-') for n in SAFE_TO_CHANGE_ON_RESUME)} may")
    changed = {name: getattr(args, name) for name in given & set(SAFE_TO_CHANGE_ON_RESUME)}
    args = Args(**{**saved, **changed, "resume": run_dir, "run_dir": run_dir})
    check_args(args)
    if checkpoint is None:
        print(f"notice: {run_dir} has no checkpoint yet: starting the run over from update 1", file=sys.stderr)
        return args, None, []
    kept = metrics_to_keep(run_dir, checkpoint["update"])
    print(f"notice: resuming {run_dir} after update {checkpoint['update']}", file=sys.stderr)
    return args, checkpoint, kept


def new_run_dir(run_name: str) -> str:
    """runs/<run name>, made atomically, so two runs started in the same second never share it."""
    os.makedirs("runs", exist_ok=True)
    path, copy = os.path.join("runs", run_name), 1
    while True:
        try:
            os.mkdir(path)
            return path
        except FileExistsError:
            copy += 1
            path = os.path.join("runs", f"{run_name}-{copy}")


def write_json_atomic(path: str, obj) -> None:
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(path + ".tmp", path)


def rng_state() -> dict:
    """Every global generator, as tensors and builtins (checkpoints load with weights_only=True)."""
    numpy_state = np.random.get_state(legacy=False)
    return {
        "python": random.getstate(),
        "numpy": {**numpy_state, "state": {"key": torch.from_numpy(numpy_state["state"]["key"].astype(np.int64)),
                                           "pos": numpy_state["state"]["pos"]}},
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None,
    }


def restore_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    numpy_state = state["numpy"]
    np.random.set_state({**numpy_state, "state": {"key": numpy_state["state"]["key"].numpy().astype(np.uint32),
                                                  "pos": numpy_state["state"]["pos"]}})
    torch.set_rng_state(state["torch"])
    if state["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class Run:
    """The run's files and counters outside the PPO loop. Use as `with Run(...) as run:`; the loop
    calls log_update() once per update and save_checkpoint() when checkpoint_due(), and stops when
    stop_requested. Leaving the block writes summary.json (completed or not) whatever happened."""

    def __init__(self, args, checkpoint, kept_metrics: list, run_name: str, description: dict, total_updates: int):
        """description: the summary's fields that name the run (env_id, num_tasks, the task length)."""
        self.args, self.description, self.total_updates = args, description, total_updates
        self.stats = checkpoint["stats"] if checkpoint is not None else {
            "updates": 0, "global_step": 0, "cumulative_reward": 0.0, "last_return": 0.0,
            "task_return_sum": [0.0] * description["num_tasks"], "task_return_count": [0] * description["num_tasks"],
            "last_scale": None, "wall_time_s": 0.0,
        }
        self.next_update, self.exit_code = self.stats["updates"] + 1, 0
        try:
            if args.resume is None:
                args.run_dir = args.run_dir or new_run_dir(run_name)
                os.makedirs(args.run_dir, exist_ok=True)
            self.dir = args.run_dir
            self.path = {name: os.path.join(self.dir, name) for name in RUN_FILES}
            with open(self.path["metrics.jsonl"] + ".tmp", "w") as f:
                f.writelines(kept_metrics)  # the resumed run's lines up to its checkpoint, or none
            os.replace(self.path["metrics.jsonl"] + ".tmp", self.path["metrics.jsonl"])
            self.metrics = open(self.path["metrics.jsonl"], "a")
            self.wandb = None
            self.write_summary(completed=False)
        except OSError as error:  # a read-only or full disk, a path through a file
            refuse(f"cannot write the run's files in {args.run_dir or 'runs'}: {error.strerror or error}")
        self.session_start, self.session_start_step = time.time(), self.stats["global_step"]
        self.wall_time_before, self.last_print = self.stats["wall_time_s"], 0.0
        self.stop_requested = 0  # the signal that asked for a stop: SIGINT (Ctrl-C) or SIGTERM
        signal.signal(signal.SIGINT, self._request_stop)
        signal.signal(signal.SIGTERM, self._request_stop)
        # A resumed run logs on to its own W&B run, unless the environment names one (`wandb agent`
        # opens a run per grid point and passes its id in WANDB_RUN_ID).
        self.wandb_run_id = checkpoint.get("wandb_run_id") if checkpoint is not None else None
        if args.track:
            import wandb

            try:
                wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, config=dataclasses.asdict(args),
                           name=os.path.basename(os.path.normpath(self.dir)), dir=self.dir, resume="allow",
                           id=os.environ.get("WANDB_RUN_ID", self.wandb_run_id))  # None: W&B picks one
            except Exception as error:  # no login, no network: W&B's own errors run over many lines
                refuse(f"--track: W&B did not start ({type(error).__name__}: {str(error).splitlines()[0]}); "
                       "log in with `wandb login`, or set WANDB_MODE=offline")
            self.wandb, self.wandb_run_id = wandb, wandb.run.id

    def _request_stop(self, signum, frame):
        if self.stop_requested:  # a second signal stops at once
            raise KeyboardInterrupt
        self.stop_requested = signum
        print(f"\nnotice: {signal.Signals(signum).name}: stopping after this update (again to stop now)",
              file=sys.stderr, flush=True)

    def __enter__(self):
        return self

    def __exit__(self, error_type, error, traceback):
        failed_write = isinstance(error, OSError)  # a disk that filled up or went read-only mid-run
        if error_type is not None:  # a crash or a second Ctrl-C: the files keep what was done
            try:
                self.write_summary(completed=False)
            except OSError:
                pass
        self.metrics.close()
        if self.wandb is not None:
            self.wandb.finish(exit_code=1 if error_type is not None else 0)
        if failed_write:
            print(f"error: writing the run's files failed ({error.strerror or error}) after update "
                  f"{self.stats['updates']}; once it is fixed, continue with --resume {self.dir}", file=sys.stderr)
            self.exit_code = 2
        return failed_write

    def log_update(self, task: int, steps: int, episode_returns: list, scale, fields: dict, label: str = "") -> None:
        """One metrics line: the update's counters, the mean return of the episodes that ended in its
        rollout (None if none did) and the script's own fields; then the accumulators and progress."""
        stats = self.stats
        update = stats["updates"] + 1
        episode_return = sum(episode_returns) / len(episode_returns) if episode_returns else None
        stats["updates"], stats["global_step"] = update, stats["global_step"] + steps
        if episode_return is not None:
            stats["last_return"] = episode_return
            stats["task_return_sum"][task] += episode_return
            stats["task_return_count"][task] += 1
        stats["cumulative_reward"] += stats["last_return"]
        stats["last_scale"] = scale
        now = time.time()
        stats["wall_time_s"] = self.wall_time_before + now - self.session_start
        sps = int((stats["global_step"] - self.session_start_step) / max(now - self.session_start, 1e-9))
        row = {"update": update, "global_step": stats["global_step"], "task": task, "episode_return": episode_return,
               "episodes": len(episode_returns), "scale": scale, "sps": sps, **fields}
        self.metrics.write(json.dumps(row) + "\n")
        self.metrics.flush()
        if self.wandb is not None:
            self.wandb.log({k: v for k, v in row.items() if not isinstance(v, list)}, step=stats["global_step"])
        if sys.stdout.isatty() or now - self.last_print >= 10 or update == self.total_updates:
            scale_text = "-" if scale is None else f"{scale:.4g}"
            line = (f"task {task + 1}/{self.description['num_tasks']} {label}update {update}/{self.total_updates} "
                    f"step {stats['global_step']} return {stats['last_return']:.1f} S {scale_text} sps {sps}")
            print(f"\r{line}\033[K" if sys.stdout.isatty() else line, end="" if sys.stdout.isatty() else "\n",
                  flush=True)
            self.last_print = now

    def checkpoint_due(self) -> bool:
        """A periodic checkpoint is due (end() saves the last one, and the one of a stopped run)."""
        every, updates = self.args.checkpoint_every, self.stats["updates"]
        return every > 0 and updates % every == 0 and updates < self.total_updates

    def save_checkpoint(self, state: dict, completed: bool = False) -> None:
        """The script's state (models, optimizer, its own generators) with the run's counters, args and
        every global generator, written atomically; then summary.json."""
        checkpoint = {**state, "script": SCRIPT, "format": CHECKPOINT_FORMAT, "update": self.stats["updates"],
                      "stats": self.stats, "args": dataclasses.asdict(self.args), "rng": rng_state(),
                      "wandb_run_id": self.wandb_run_id}
        torch.save(checkpoint, self.path["checkpoint.pt"] + ".tmp")
        os.replace(self.path["checkpoint.pt"] + ".tmp", self.path["checkpoint.pt"])
        self.write_summary(completed)

    def write_summary(self, completed: bool) -> None:
        stats = self.stats
        task_means = [s / n if n else None for s, n in zip(stats["task_return_sum"], stats["task_return_count"])]
        write_json_atomic(self.path["summary.json"], {
            "script": SCRIPT,
            **self.description,
            "optimizer": self.args.optimizer,
            "seed": self.args.seed,
            "updates": stats["updates"],
            "total_timesteps": stats["global_step"],
            "completed": completed,
            "cumulative_reward": stats["cumulative_reward"],
            "task_mean_return": task_means,
            "final_scale": stats["last_scale"],
            "wall_time_s": stats["wall_time_s"],
            "sps": int(stats["global_step"] / max(stats["wall_time_s"], 1e-9)),
            "args": dataclasses.asdict(self.args),
        })

    def end(self, state: dict) -> None:
        """After the loop: a last checkpoint (always when interrupted), the summary, and one line.
        An interrupted run's exit_code is 128 + the signal (130 for Ctrl-C, 143 for SIGTERM)."""
        completed = self.stats["updates"] == self.total_updates
        if self.args.checkpoint_every > 0 or not completed:
            self.save_checkpoint(state, completed)
        else:
            self.write_summary(completed)
        if sys.stdout.isatty():
            print()
        if not completed:
            print(f"interrupted after update {self.stats['updates']}/{self.total_updates}; continue with "
                  f"--resume {self.dir}", file=sys.stderr)
            self.exit_code = 128 + (self.stop_requested or signal.SIGINT)
            return
        print(f"done: cumulative_reward {self.stats['cumulative_reward']:.1f}, outputs in {self.dir}")


# ==================================================================================================
# End of the run bookkeeping.
# ==================================================================================================


if __name__ == "__main__":
    args, checkpoint, kept_metrics = parse_cli()
    games, num_actions = resolve_games(args.games)
    num_tasks = args.num_tasks or len(games)
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    updates_per_task = args.steps_per_task // batch_size
    total_updates = num_tasks * updates_per_task
    warmstart_updates = -(-args.warmstart_steps // batch_size)  # rounded up
    task_games = [games[task % len(games)] for task in range(num_tasks)]
    obs_shape = observation_shape(args)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    env_seed_rng = np.random.default_rng(args.seed)
    if args.cuda and not torch.cuda.is_available():
        print("notice: CUDA not available, running on CPU", file=sys.stderr)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")

    games_label = args.games if args.games in GAME_SETS else "-".join(name for name, _ in games)
    run_name = f"{games_label}__{args.exp_name}__{args.optimizer}__{args.seed}__{int(time.time())}"
    description = {"env_id": [name for name, _ in games], "num_tasks": num_tasks, "updates_per_task": updates_per_task,
                   "steps_per_task": args.steps_per_task}
    with Run(args, checkpoint, kept_metrics, run_name, description, total_updates) as run:
        agent = Agent(obs_shape, num_actions).to(device)
        adam = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps)

        def make_trac():
            """TRAC from the weights as they are: around a fresh Adam (eps trac_adam_eps), or, after a warm
            start with --no-warmstart-fresh-adam, around the warm-started one."""
            if args.warmstart_steps > 0 and not args.warmstart_fresh_adam:
                return TRAC(adam)
            return TRAC(torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=args.trac_adam_eps))

        trac_active = args.optimizer == "trac" and warmstart_updates == 0
        reward_stats = None  # the reward normalizer's statistics, for a resume in mid-task
        if checkpoint is not None:
            agent.load_state_dict(checkpoint["agent"])
            trac_active = checkpoint["trac_active"]
            reward_stats = checkpoint["reward_normalizer"]
        optimizer = make_trac() if trac_active else adam
        if checkpoint is not None:
            optimizer.load_state_dict(checkpoint["optimizer"])
            restore_rng_state(checkpoint["rng"])
            env_seed_rng.bit_generator.state = checkpoint["env_seeds"]

        # Rollout storage, allocated once; observations stay uint8 until the network converts them.
        obs_buf = torch.zeros((args.num_steps, args.num_envs) + obs_shape, dtype=torch.uint8, device=device)
        actions_buf = torch.zeros((args.num_steps, args.num_envs), dtype=torch.long, device=device)
        logprobs_buf = torch.zeros((args.num_steps, args.num_envs), device=device)
        rewards_buf = torch.zeros((args.num_steps, args.num_envs), device=device)
        dones_buf = torch.zeros((args.num_steps, args.num_envs), device=device)
        values_buf = torch.zeros((args.num_steps, args.num_envs), device=device)
        advantages_buf = torch.zeros((args.num_steps, args.num_envs), device=device)

        def checkpoint_state():
            return {"agent": agent.state_dict(), "optimizer": optimizer.state_dict(), "trac_active": trac_active,
                    "env_seeds": env_seed_rng.bit_generator.state,
                    "reward_normalizer": normalizer.state() if normalizer is not None else None}

        envs, normalizer, current_task = None, None, None
        for update in range(run.next_update, total_updates + 1):
            task = (update - 1) // updates_per_task
            game, rom_id = task_games[task]
            if task != current_task:
                if envs is not None:
                    # Drop the old env before building the next one so its worker threads are joined
                    # first; the C++ side has no close() of its own and frees everything on destruction.
                    envs.close()
                    envs = None
                envs, obs = make_envs(rom_id, args, env_seed_rng)
                next_obs = torch.as_tensor(obs, device=device)
                next_done = torch.zeros(args.num_envs, device=device)
                episode_returns = np.zeros(args.num_envs)
                if args.reward_processing == "normalize":  # fresh statistics at each game
                    normalizer = RewardNormalizer(args.num_envs)
                    if reward_stats is not None and current_task is None and (update - 1) % updates_per_task:
                        normalizer.load(reward_stats)
                current_task = task
            if not trac_active and args.optimizer == "trac" and update > warmstart_updates:
                optimizer = make_trac()  # the warm-started weights become TRAC's reference point
                trac_active = True

            # rollout
            finished_returns, raw_reward_sum = [], 0.0
            rollout_start, env_time = time.perf_counter(), 0.0
            with torch.inference_mode():
                for step in range(args.num_steps):
                    obs_buf[step] = next_obs
                    dones_buf[step] = next_done
                    action, logprob, _, value = agent.get_action_and_value(next_obs)
                    actions_buf[step] = action
                    logprobs_buf[step] = logprob
                    values_buf[step] = value
                    actions = action.cpu().numpy()  # waits for the policy's forward pass
                    env_start = time.perf_counter()
                    obs, reward, terminated, truncated, _ = envs.step(actions)
                    env_time += time.perf_counter() - env_start
                    done = terminated | truncated
                    if args.reward_processing == "sign":
                        learned = np.sign(reward)
                    elif args.reward_processing == "normalize":
                        learned = normalizer(reward, done)
                    else:
                        learned = reward
                    rewards_buf[step] = torch.as_tensor(learned, dtype=torch.float32, device=device)
                    next_obs = torch.as_tensor(obs, device=device)
                    next_done = torch.as_tensor(done, dtype=torch.float32, device=device)
                    raw_reward_sum += float(reward.sum())
                    episode_returns += reward
                    finished_returns += episode_returns[done].tolist()
                    episode_returns[done] = 0.0

            rollout_time = time.perf_counter() - rollout_start

            # bootstrap value (a truncation at max_episode_frames counts as a termination, as CleanRL's)
            with torch.no_grad():
                next_value = agent.get_value(next_obs)
                last_gae = torch.zeros(args.num_envs, device=device)
                for t in reversed(range(args.num_steps)):
                    if t == args.num_steps - 1:
                        next_nonterminal, bootstrap = 1.0 - next_done, next_value
                    else:
                        next_nonterminal, bootstrap = 1.0 - dones_buf[t + 1], values_buf[t + 1]
                    delta = rewards_buf[t] + args.gamma * bootstrap * next_nonterminal - values_buf[t]
                    last_gae = delta + args.gamma * args.gae_lambda * next_nonterminal * last_gae
                    advantages_buf[t] = last_gae
                returns = advantages_buf + values_buf
            b_obs = obs_buf.reshape((-1,) + obs_shape)
            b_actions = actions_buf.reshape(-1)
            b_logprobs = logprobs_buf.reshape(-1)
            b_advantages = advantages_buf.reshape(-1)
            b_returns = returns.reshape(-1)
            b_values = values_buf.reshape(-1)
            if args.norm_adv:  # once over the whole batch, as the official code
                b_advantages = (b_advantages - b_advantages.mean()) / (b_advantages.std() + 1e-8)

            # optimize
            update_start = time.perf_counter()
            loss_sums = torch.zeros(5, device=device)  # read once per update: minibatches never wait on the host
            for epoch in range(args.update_epochs):
                permutation = torch.randperm(batch_size, device=device)
                for start in range(0, batch_size, minibatch_size):
                    mb = permutation[start:start + minibatch_size]
                    _, new_logprob, entropy, new_value = agent.get_action_and_value(b_obs[mb], b_actions[mb])
                    log_ratio = new_logprob - b_logprobs[mb]
                    ratio = log_ratio.exp()
                    with torch.no_grad():
                        approx_kl = ((ratio - 1) - log_ratio).mean()
                        clipfrac = ((ratio - 1.0).abs() > args.clip_coef).float().mean()
                    mb_advantages = b_advantages[mb]
                    pg_loss = torch.max(
                        -mb_advantages * ratio,
                        -mb_advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef),
                    ).mean()
                    if args.clip_vloss:
                        v_clipped = b_values[mb] + torch.clamp(new_value - b_values[mb], -args.clip_coef, args.clip_coef)
                        v_loss = 0.5 * torch.max((new_value - b_returns[mb]) ** 2, (v_clipped - b_returns[mb]) ** 2).mean()
                    else:
                        v_loss = 0.5 * ((new_value - b_returns[mb]) ** 2).mean()
                    entropy_loss = entropy.mean()
                    loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss

                    optimizer.zero_grad()
                    loss.backward()
                    if args.max_grad_norm > 0:
                        nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    optimizer.step()
                    loss_sums += torch.stack([pg_loss, v_loss, entropy_loss, approx_kl, clipfrac]).detach()
            policy_loss, value_loss, entropy_mean, approx_kl_mean, clipfrac_mean = (
                loss_sums / (args.update_epochs * args.num_minibatches)).tolist()  # waits for the update
            update_time = time.perf_counter() - update_start

            # log
            fields = {
                "game": game,
                "policy_loss": policy_loss,
                "value_loss": value_loss,
                "entropy": entropy_mean,
                "approx_kl": approx_kl_mean,
                "clipfrac": clipfrac_mean,
                "learning_rate": optimizer.param_groups[0]["lr"],
                "raw_reward_mean": raw_reward_sum / batch_size,
                "learned_reward_mean": float(rewards_buf.mean()),
                "nonfinite_steps": optimizer.nonfinite_steps if trac_active else None,
                "env_time_s": env_time,
                "inference_time_s": rollout_time - env_time,
                "update_time_s": update_time,
                "peak_gpu_memory_mib": torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else None,
            }
            scale = float(optimizer.scale) if trac_active else None
            run.log_update(task, batch_size, finished_returns, scale, fields, label=f"{game} ")
            if run.checkpoint_due():
                run.save_checkpoint(checkpoint_state())
            if run.stop_requested:
                break
        run.end(checkpoint_state())
        if envs is not None:
            envs.close()
    sys.exit(run.exit_code)
