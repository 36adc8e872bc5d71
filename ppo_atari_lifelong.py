"""Lifelong PPO on Atari: each task is a different game with the same number of actions.

The games play in turn (cycling when --num-tasks exceeds them) on ale-py's C++ vector env, minimal action set, with
the official code's setup and PPO by default, raw rewards included (a new game shifts their scale too, which the
paper counts as part of the shift). A resumed run restores all but the emulators: the envs start fresh episodes.

    python ppo_atari_lifelong.py --games Qbert,SpaceInvaders --num-tasks 4 --steps-per-task 1000000
    python ppo_atari_lifelong.py --resume runs/<run name>
"""

import dataclasses
import difflib
import functools
import math
import os
import signal
import sys
import time
from typing import Literal, Optional

# Ctrl-C before the run's own handlers are in place (importing, parsing, starting W&B): one line and exit code 130
signal.signal(signal.SIGINT, lambda signum, frame: sys.exit(print("\ninterrupted while starting", file=sys.stderr) or 130))

import ale_py
import numpy as np
import torch
import torch.nn as nn
from ale_py import roms
from ale_py.vector_env import AtariVectorEnv
from gymnasium.vector import AutoresetMode

from trac import TRAC

GAME_SETS = {
    "atari6": ["BasicMath", "Qbert", "SpaceInvaders", "UpNDown", "Galaxian", "Bowling", "DemonAttack", "NameThisGame"],
    "atari9": ["LostLuggage", "VideoPinball", "BeamRider", "Asterix", "Enduro", "CrazyClimber", "MsPacman", "Koolaid"],
}
PREPROCESSING = {  # ale-py's AtariVectorEnv settings of each --preprocessing
    "official": dict(
        img_height=210,
        img_width=160,
        grayscale=False,
        stack_num=1,
        frameskip=4,
        maxpool=False,
        noop_max=0,
        use_fire_reset=False,
        repeat_action_probability=0.25,
    ),
    "deepmind": dict(
        img_height=84,
        img_width=84,
        grayscale=True,
        stack_num=4,
        frameskip=4,
        maxpool=True,
        noop_max=30,
        use_fire_reset=True,
        repeat_action_probability=0.0,
    ),
}
OBS_SHAPES = {"official": (1, 210, 160, 3), "deepmind": (4, 84, 84)}  # what AtariVectorEnv returns: (stack, H, W[, 3])


@dataclasses.dataclass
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
    """the games in order: atari6, atari9, or ale-py games with one action count, comma-separated (Qbert,SpaceInvaders)"""
    num_tasks: int = 0
    """the number of tasks (pieces of the lifelong schedule); 0: one per game in --games"""
    steps_per_task: int = 4_000_000
    """environment steps per task (all envs together); a remainder smaller than one batch is not played"""
    preprocessing: Literal["official", "deepmind"] = "official"
    """official: one 210x160 RGB frame, skip 4, no max-pool, sticky 0.25; deepmind: 84x84 gray x 4, max-pool, resets"""
    max_episode_frames: int = 108_000
    """episodes are truncated after this many emulator frames (108000: 30 minutes of play, the ALE default)"""
    raw_pixels: bool = False
    """raw 0-255 floats into the network, as the official code, not pixels / 255 (the initial policy is far from neutral)"""
    reset_every_rollout: bool = False
    """as the official code: each game restarts at each rollout; a return is logged at a game over only (segments summed)"""
    env_threads: int = 0
    """worker threads of the ale-py vector environment; 0 means min(num_envs, CPU count)"""

    # Optimizer
    optimizer: Literal["adam", "trac"] = "trac"
    """adam: Adam alone; trac: TRAC wrapping the same Adam"""
    learning_rate: float = 1e-3
    """Adam's learning rate, alone or inside TRAC (constant: a lifelong run has no end to anneal towards)"""
    adam_eps: float = 1e-5
    """the epsilon of Adam alone (and of the warm start's Adam)"""
    trac_adam_eps: float = 1e-8
    """the epsilon of the Adam inside TRAC (the official code: torch's default)"""
    trac_betas: str = "0.9,0.99,0.999,0.9999,0.99999,0.999999"
    """with trac: the tuners' discount factors, comma-separated, each in [0, 1)"""
    trac_eps: float = 1e-8
    """with trac: the tuners' eps (their output's scale and their denominator's guard)"""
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
    """continue the run in this run dir with its own flags (only --cuda, --track, W&B names, --checkpoint-every may change)"""


@functools.lru_cache  # validate_args and the run both need it: the ROMs are read once
def resolve_games(spec: str) -> tuple:
    """The games as (CamelCase name, ale-py ROM id) pairs, and their common action count."""
    names = list(GAME_SETS[spec]) if spec in GAME_SETS else [name.strip() for name in spec.split(",") if name.strip()]
    if not names:
        raise ValueError(f"--games {spec!r} names no game")
    # ale-py's ROM ids are snake_case ("up_n_down"): matched without underscores, either spelling works.
    camel_case = {rom_id: "".join(part.capitalize() for part in rom_id.split("_")) for rom_id in roms.get_all_rom_ids()}
    rom_by_key = {rom_id.replace("_", ""): rom_id for rom_id in camel_case}
    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Warning)  # no start-up banner on stderr
    games, counts = [], {}
    for name in names:
        rom_id = rom_by_key.get(name.replace("_", "").lower())
        if rom_id is None:
            close = ", ".join(difflib.get_close_matches(name, camel_case.values(), n=3))
            raise ValueError(f"unknown game {name!r}: not an ale-py ROM" + (f" (did you mean {close}?)" if close else ""))
        games.append((camel_case[rom_id], rom_id))
        ale = ale_py.ALEInterface()  # one emulator, no threads: cheaper than a vector env for the action count
        ale.loadROM(str(roms.get_rom_path(rom_id)))
        counts[camel_case[rom_id]] = len(ale.getMinimalActionSet())
    if len(set(counts.values())) > 1:
        listed = ", ".join(f"{name}={count}" for name, count in counts.items())
        raise ValueError(f"the games differ in action count ({listed}); one policy head needs one count")
    return tuple(games), next(iter(counts.values()))


def parse_betas(text: str) -> tuple:
    """--trac-betas "0.9,0.99" -> (0.9, 0.99); () when it is not a list of numbers."""
    try:
        return tuple(float(beta) for beta in text.split(","))
    except ValueError:
        return ()


def validate_args(args: Args) -> None:
    """A ValueError, its message one line, for flags that cannot make a run (parse_cli refuses them with it)."""
    for rule, holds, names in (  # before the checks below, which divide by some of these
        (
            "positive",
            lambda value: value > 0,
            (
                "num_envs",
                "num_steps",
                "num_minibatches",
                "update_epochs",
                "steps_per_task",
                "max_episode_frames",
                "learning_rate",
                "adam_eps",
                "trac_adam_eps",
                "trac_eps",
                "clip_coef",
            ),
        ),
        (
            ">= 0",
            lambda value: value >= 0,
            ("num_tasks", "warmstart_steps", "checkpoint_every", "env_threads", "ent_coef", "vf_coef", "max_grad_norm"),
        ),
        ("in [0, 1]", lambda value: 0 <= value <= 1, ("gamma", "gae_lambda")),
        (f"at most {2**31 - 1}", lambda value: value <= 2**31 - 1, ("max_episode_frames", "env_threads")),  # C ints
    ):
        for name in names:
            if not holds(getattr(args, name)):
                raise ValueError(f"--{name.replace('_', '-')} must be {rule}, got {getattr(args, name)}")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches != 0:
        raise ValueError(
            f"batch {batch_size} (--num-envs {args.num_envs} x --num-steps {args.num_steps}) "
            f"is not divisible by --num-minibatches {args.num_minibatches}"
        )
    if args.steps_per_task < batch_size:
        raise ValueError(f"--steps-per-task {args.steps_per_task} is smaller than one batch ({batch_size} steps)")
    if args.norm_adv and batch_size < 2:  # the std of one advantage is NaN: every update would be NaN
        raise ValueError(
            f"batch {batch_size} (--num-envs {args.num_envs} x --num-steps {args.num_steps}) is too small to "
            "normalize advantages over: at least 2 steps, or --no-norm-adv"
        )
    if args.warmstart_steps > 0 and args.optimizer != "trac":
        raise ValueError("--warmstart-steps needs --optimizer trac (it is the Adam phase before TRAC)")
    if not parse_betas(args.trac_betas) or not all(0 <= beta < 1 for beta in parse_betas(args.trac_betas)):
        raise ValueError(f"--trac-betas must be comma-separated numbers in [0, 1), got {args.trac_betas!r}")
    for name in ("trac_betas", "trac_eps"):
        if getattr(args, name) != getattr(Args, name) and args.optimizer != "trac":
            raise ValueError(f"--{name.replace('_', '-')} needs --optimizer trac, got {args.optimizer}")
    games, _ = resolve_games(args.games)  # ValueError: an unknown game, or games of different action counts
    num_tasks = args.num_tasks or len(games)
    if args.warmstart_steps >= num_tasks * (args.steps_per_task // batch_size) * batch_size:
        raise ValueError(f"--warmstart-steps {args.warmstart_steps} leaves no update for TRAC")


def memory_needs(args: Args) -> dict:
    """{the flags behind a size: about the bytes it needs}, for a refusal before a run that cannot fit."""
    batch_size, num_tasks = args.num_envs * args.num_steps, args.num_tasks or len(resolve_games(args.games)[0])
    # An emulator holds about 2.2 MiB, the rollout uint8 observations, a minibatch's passes ~100 floats per input value.
    frame, minibatch_size = math.prod(OBS_SHAPES[args.preprocessing]), batch_size // args.num_minibatches
    return {
        f"--num-envs {args.num_envs}": args.num_envs * 4 * 2**20,
        f"--num-envs {args.num_envs} x --num-steps {args.num_steps}": (batch_size + minibatch_size * 400) * frame,
        f"--num-tasks {num_tasks}": num_tasks * 2**10,
    }  # a task's counters: 1 KiB


def make_envs(rom_id: str, args: Args, seed_rng: np.random.Generator):
    # SAME_STEP autoreset: a done step holds the next episode's first observation; env i stays in row i (batch_size 0)
    envs = AtariVectorEnv(
        rom_id,
        args.num_envs,
        num_threads=args.env_threads,
        autoreset_mode=AutoresetMode.SAME_STEP,
        reward_clipping=False,
        max_num_frames_per_episode=args.max_episode_frames,
        **PREPROCESSING[args.preprocessing],
    )
    # seeds from a checkpointed generator (the other scripts' way, from where the run is, would change the numbers)
    obs, _ = envs.reset(seed=seed_rng.integers(0, 2**31 - 1, size=args.num_envs))
    return envs, obs


class RewardNormalizer:
    """The official VecNormalize(ob=False): rewards / the running std of 0.99-discounted returns, clipped to +-10."""

    def __init__(self, num_envs: int, gamma: float = 0.99, clip: float = 10.0, epsilon: float = 1e-8):
        self.returns, self.mean, self.var, self.count = np.zeros(num_envs), 0.0, 1.0, 1e-4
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


def init_layer(layer: nn.Module, gain: Optional[float] = None) -> nn.Module:
    """Zero biases; Xavier-uniform weights (the IMPALA CNN), or orthogonal ones of this gain (the heads)."""
    if gain is None:
        nn.init.xavier_uniform_(layer.weight)
    else:
        nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class ResidualBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv0 = init_layer(nn.Conv2d(channels, channels, kernel_size=3, padding=1))
        self.conv1 = init_layer(nn.Conv2d(channels, channels, kernel_size=3, padding=1))

    def forward(self, x):
        return x + self.conv1(torch.relu(self.conv0(torch.relu(x))))


class ConvSequence(nn.Module):
    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = init_layer(nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1))
        self.pool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.res0, self.res1 = ResidualBlock(out_channels), ResidualBlock(out_channels)

    def forward(self, x):
        return self.res1(self.res0(self.pool(self.conv(x))))


def nonfinite_logits(inputs: torch.Tensor, agent: nn.Module) -> FloatingPointError:
    """The error for logits that are not finite (the weights are, checked after each update): an input past float32's
    range (not the updates' fault), or weights that the updates grew until the forward pass overflows."""
    if not torch.isfinite(inputs.float()).all():
        return FloatingPointError("the observations are not finite in float32 (they overflow it: not the updates' fault)")
    largest = max(float(weight.detach().abs().max()) for weight in agent.parameters())
    return FloatingPointError(f"the policy's logits are not finite (the updates diverged: a weight reached {largest:.3g})")


class Agent(nn.Module):
    """IMPALA CNN (channels 16, 32, 32) and Linear policy and value heads, on uint8 (stack, H, W[, 3]) observations."""

    def __init__(self, obs_shape: tuple, num_actions: int, raw_pixels: bool = False):
        super().__init__()
        self.pixel_divisor = 1.0 if raw_pixels else 255.0
        channels, height, width = obs_shape[0] * math.prod(obs_shape[3:]), obs_shape[1], obs_shape[2]  # stack x colours
        blocks = []
        for out_channels in (16, 32, 32):
            blocks.append(ConvSequence(channels, out_channels))
            channels = out_channels
            height, width = (height + 1) // 2, (width + 1) // 2  # the pool's padding keeps the edge rows
        self.network = nn.Sequential(
            *blocks, nn.ReLU(), nn.Flatten(), init_layer(nn.Linear(channels * height * width, 256)), nn.ReLU()
        )
        self.actor = init_layer(nn.Linear(256, num_actions), gain=0.01)
        self.critic = init_layer(nn.Linear(256, 1), gain=1.0)

    def network_input(self, obs):  # uint8 observations as the CNN takes them
        if obs.dim() == 5:  # (N, stack, H, W, colour) -> (N, stack * colour, H, W)
            obs = obs.permute(0, 1, 4, 2, 3).flatten(1, 2)
        return obs.float() / self.pixel_divisor

    def features(self, obs):
        return self.network(self.network_input(obs))

    def get_value(self, obs):
        return self.critic(self.features(obs)).squeeze(1)

    def get_action_and_value(self, obs, action=None):
        hidden = self.features(obs)
        log_probs = torch.log_softmax(self.actor(hidden), dim=1)
        if action is None:
            if not torch.isfinite(log_probs).all():  # on CUDA, multinomial would die with a device-side assert
                raise nonfinite_logits(obs, self)
            action = torch.multinomial(log_probs.exp(), 1).squeeze(1)
        log_prob = log_probs.gather(1, action.unsqueeze(1)).squeeze(1)
        entropy = -(log_probs.exp() * log_probs).sum(1)
        return action, log_prob, entropy, self.critic(hidden).squeeze(1)


def make_optimizer(agent: Agent, args: Args, use_trac: bool, warmed_up=None):
    """Adam, or TRAC from the weights as they are around a fresh Adam (the official code); at the end of a warm start
    with --no-warmstart-fresh-adam, TRAC around `warmed_up`, the Adam that warmed up."""
    if use_trac and warmed_up is not None and not args.warmstart_fresh_adam:
        base = warmed_up
    else:
        eps = args.trac_adam_eps if use_trac else args.adam_eps
        base = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=eps)
    return TRAC(base, betas=parse_betas(args.trac_betas), eps=args.trac_eps) if use_trac else base


def main():
    args, checkpoint = parse_cli(Args, validate_args, memory_needs)
    games, num_actions = resolve_games(args.games)
    num_tasks = args.num_tasks or len(games)
    batch_size = args.num_envs * args.num_steps
    minibatch_size, updates_per_task = batch_size // args.num_minibatches, args.steps_per_task // batch_size
    total_updates = updates_per_task * num_tasks
    warmstart_updates = -(-args.warmstart_steps // batch_size)  # rounded up
    obs_shape = OBS_SHAPES[args.preprocessing]

    torch.manual_seed(args.seed)  # the one global generator the run draws from: envs and tasks have their own
    torch.backends.cudnn.deterministic = args.torch_deterministic
    env_seed_rng = np.random.default_rng(args.seed)
    if args.cuda and not torch.cuda.is_available():
        print("notice: CUDA not available, running on CPU", file=sys.stderr)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")

    games_label = args.games if args.games in GAME_SETS else "-".join(name for name, _ in games)
    run_name = f"{games_label}__{args.exp_name}__{args.optimizer}__{args.seed}__{int(time.time())}"
    description = {
        "env_id": [name for name, _ in games],
        "num_tasks": num_tasks,
        "updates_per_task": updates_per_task,
        "steps_per_task": args.steps_per_task,
    }
    with Run(args, checkpoint, run_name, description, total_updates) as run:
        agent = Agent(obs_shape, num_actions, args.raw_pixels).to(device)
        initial_weights = [p.detach().clone() for p in agent.parameters()]  # distance_from_init's
        trac_active = checkpoint["trac_active"] if checkpoint else args.optimizer == "trac" and warmstart_updates == 0
        if checkpoint is not None:
            agent.load_state_dict(checkpoint["agent"])
            # a checkpoint saved before the diagnostics has none: the fresh agent's are the same (built after the seed)
            initial_weights = [w.to(device) for w in checkpoint.get("initial_weights", initial_weights)]
        optimizer = make_optimizer(agent, args, trac_active)
        if checkpoint is not None:
            optimizer.load_state_dict(checkpoint["optimizer"])
            run.restore_rng(checkpoint)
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
            return {
                "agent": agent.state_dict(),
                "optimizer": optimizer.state_dict(),
                "trac_active": trac_active,
                "initial_weights": initial_weights,
                "env_seeds": env_seed_rng.bit_generator.state,
                "reward_normalizer": normalizer.state() if normalizer is not None else None,
            }

        envs, normalizer, current_task = None, None, None
        for update in range(run.next_update, total_updates + 1):
            task = (update - 1) // updates_per_task
            game, rom_id = games[task % len(games)]
            if task != current_task:
                envs = None  # frees the last game's emulators and threads (ale-py has no close()) before the next starts
                envs, obs = make_envs(rom_id, args, env_seed_rng)
                next_obs, next_done = torch.as_tensor(obs, device=device), torch.zeros(args.num_envs, device=device)
                if current_task is None or not args.reset_every_rollout:  # the official logger carries them on
                    episode_returns = np.zeros(args.num_envs)
                if args.reward_processing == "normalize":  # fresh statistics at each game, or the checkpoint's
                    normalizer = RewardNormalizer(args.num_envs)
                    if checkpoint is not None and current_task is None and (update - 1) % updates_per_task:
                        normalizer.load(checkpoint["reward_normalizer"])
                current_task = task
            elif args.reset_every_rollout:  # episodes cut here go on in episode_returns, as the official logger's
                next_obs = torch.as_tensor(envs.reset()[0], device=device)
                if normalizer is not None:
                    normalizer.returns[:] = 0.0
            if not trac_active and args.optimizer == "trac" and update > warmstart_updates:
                optimizer = make_optimizer(agent, args, True, warmed_up=optimizer)  # the weights reached: TRAC's reference
                trac_active = True

            # rollout
            finished_returns, raw_reward_sum, env_time, rollout_start = [], 0.0, 0.0, time.perf_counter()
            with torch.inference_mode():
                for step in range(args.num_steps):
                    obs_buf[step], dones_buf[step] = next_obs, next_done
                    action, logprob, _, value = agent.get_action_and_value(next_obs)
                    actions_buf[step], logprobs_buf[step], values_buf[step] = action, logprob, value
                    actions = action.cpu().numpy()  # waits for the policy's forward pass
                    env_start = time.perf_counter()
                    obs, reward, terminated, truncated, _ = envs.step(actions)
                    env_time += time.perf_counter() - env_start
                    done = terminated | truncated
                    learned = normalizer(reward, done) if normalizer is not None else reward
                    learned = np.sign(learned) if args.reward_processing == "sign" else learned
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
            b_actions, b_logprobs, b_values = actions_buf.reshape(-1), logprobs_buf.reshape(-1), values_buf.reshape(-1)
            b_advantages, b_returns = advantages_buf.reshape(-1), returns.reshape(-1)
            if args.norm_adv:  # once over the whole batch, as the official code
                b_advantages = (b_advantages - b_advantages.mean()) / (b_advantages.std() + 1e-8)

            # optimize
            update_start, clips_before = time.perf_counter(), optimizer.clipped_steps if trac_active else None
            logged_sums = 0  # of `logged`, what metrics.jsonl and W&B get (update means); read once per update
            for epoch in range(args.update_epochs):
                permutation = torch.randperm(batch_size, device=device)
                for start in range(0, batch_size, minibatch_size):
                    mb = permutation[start : start + minibatch_size]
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
                    if args.max_grad_norm > 0:  # it returns the norm before clipping
                        grad_norm = nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    else:
                        grad_norm = nn.utils.get_total_norm([p.grad for p in agent.parameters() if p.grad is not None])
                    optimizer.step()
                    logged = {
                        "policy_loss": pg_loss,
                        "value_loss": v_loss,
                        "entropy": entropy_loss,
                        "approx_kl": approx_kl,
                        "clipfrac": clipfrac,
                        "grad_norm": grad_norm,  # before clipping
                    }  # add an entry here to log another
                    logged_sums = logged_sums + torch.stack(list(logged.values())).detach()  # no host sync
            num_minibatches = args.update_epochs * args.num_minibatches
            logged_means = dict(zip(logged, (logged_sums / num_minibatches).tolist()))  # waits for the update
            update_time = time.perf_counter() - update_start
            if not all(param.isfinite().all() for param in agent.parameters()):  # before a checkpoint keeps them
                raise FloatingPointError("the weights are not finite (the updates diverged)")

            # log: one metrics.jsonl row (add a field here to log it)
            diagnostics_start = time.perf_counter()  # the weights after the update, on its rollout's every k-th step
            sample = agent.network_input(obs_buf[:: -(-batch_size // DIAGNOSTIC_ROWS)].flatten(0, 1)[:DIAGNOSTIC_ROWS])
            diagnostics = plasticity_diagnostics({"": agent.network}, sample, list(agent.parameters()), initial_weights)
            diagnostics_time = time.perf_counter() - diagnostics_start
            fields = {
                "game": game,
                **logged_means,
                **diagnostics,
                "learning_rate": optimizer.param_groups[0]["lr"],
                "raw_reward_mean": raw_reward_sum / batch_size,
                "learned_reward_mean": float(rewards_buf.mean()),
                "nonfinite_steps": optimizer.nonfinite_steps if trac_active else None,
                "scale_clips": optimizer.clipped_steps - clips_before if trac_active else None,
                "env_time_s": env_time,
                "inference_time_s": rollout_time - env_time,
                "update_time_s": update_time,
                "diagnostics_time_s": diagnostics_time,
                "peak_gpu_memory_mib": torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else None,
            }
            scale = float(optimizer.scale) if trac_active else None
            run.log_update(task, batch_size, finished_returns, scale, fields, checkpoint_state, label=f"{game} ")
            if run.stop_requested:
                break
        if envs is not None:
            envs.close()
    sys.exit(run.exit_code)


# Plasticity diagnostics, which main() logs once per update, after it, on a fixed subsample of its batch: a plain
# pass through the layers under no_grad (no hooks, no random number drawn), so no other number of the run moves.
DORMANT_TAU = 0.025  # ReDo's threshold (Sokar et al. 2023), Plasticine's (2025) for ReLU networks
RANK_DELTA = 0.01  # srank's delta (Kumar et al. 2021)
DIAGNOSTIC_ROWS = 256  # the subsample: every k-th rollout step of every env, the least k that keeps at most this many
HIDDEN_ACTIVATIONS = (nn.ReLU,)  # the trunk's: the last conv's 32 channels, the 256 units (not the
# residual blocks' inner ReLUs, which are calls, not layers)


def plasticity_diagnostics(networks: dict, inputs: torch.Tensor, params: list, initial_params: list) -> dict:
    """Each nn.Sequential of `networks` (key: its fields' suffix) on `inputs`, over the units of its HIDDEN_ACTIVATIONS
    layers (an output; a conv channel, averaged over its positions): dormant_fraction, the share of units whose mean
    |activation|, divided by the mean of that over their layer, is <= DORMANT_TAU; feature_rank, the srank of the last
    such layer's outputs, the fewest singular values that sum to 1 - RANK_DELTA of them all (0 if all are 0); both NaN
    (null in a row) if an activation is not finite (weights on their way to diverging). Then the weights, all tensors as
    one vector: weight_norm, the L2 norm of `params`; distance_from_init, that of params - init."""
    values = {}
    with torch.no_grad():
        for suffix, network in networks.items():
            x, dormant, units, finite = inputs, 0, 0, True
            for layer in network:
                x = layer(x)
                if isinstance(layer, HIDDEN_ACTIVATIONS):
                    score = x.abs().mean([dim for dim in range(x.dim()) if dim != 1])  # one per unit
                    dormant, units, features = dormant + (score <= DORMANT_TAU * score.mean()).sum(), units + len(score), x
                    finite = finite & score.isfinite().all()  # a finite mean |x|: every x finite
            singular = torch.linalg.svdvals(torch.where(finite, features, 0).flatten(1))  # descending; it fails on inf
            rank = (singular.cumsum(0) < (1 - RANK_DELTA) * singular.sum()).sum() + (singular.sum() > 0)
            values[f"dormant_fraction{suffix}"] = torch.where(finite, dormant.double() / units, math.nan)
            values[f"feature_rank{suffix}"] = torch.where(finite, rank, math.nan)
        values["weight_norm"] = torch.linalg.vector_norm(torch.stack([p.norm() for p in params]))
        distances = [(p - p0).norm() for p, p0 in zip(params, initial_params, strict=True)]
        values["distance_from_init"] = torch.linalg.vector_norm(torch.stack(distances))
    values = dict(zip(values, torch.stack([value.double() for value in values.values()]).tolist()))  # one host sync
    return {name: int(v) if name.startswith("feature_rank") and math.isfinite(v) else v for name, v in values.items()}


# ==================================================================================================
# Run bookkeeping: run dir, metrics, checkpoint, resume, signals, summary, W&B. Byte-identical in the four
# lifelong scripts (tests/test_bookkeeping.py checks it), it knows its script only by what parse_cli and
# Run are given. A fork edits the algorithm above, not this.
# ==================================================================================================
import contextlib
import fcntl
import hashlib
import importlib.metadata
import io
import json
import shutil
import subprocess
import tempfile

import tyro

SCRIPT = os.path.basename(__file__)
CHECKPOINT_FORMAT = 5  # raised whenever a checkpoint's contents change; other formats are refused
RUN_FILES = ("metrics.jsonl", "summary.json", "checkpoint.pt")
SAFE_TO_CHANGE_ON_RESUME = ("cuda", "track", "wandb_project_name", "wandb_entity", "checkpoint_every")  # watching only
PACKAGES = ("torch", "numpy", "gymnasium", "ale-py", "procgen-mirror", "minatar", "mechanic-pytorch", "trac-optimizer", "tyro")


def strict_json(value, **dumps_args) -> str:
    """JSON that every parser reads: NaN and inf become null (json.dumps writes them as bare words); the rest unchanged."""
    return json.dumps(json.loads(json.dumps(value), parse_constant=lambda _: None), **dumps_args)


def refuse(message: str) -> None:
    """Stop before any work starts: one line on stderr, exit code 2."""
    sys.exit(print(f"error: {message}", file=sys.stderr) or 2)


def parse_cli(Args, validate_args, memory_needs):
    """(args, checkpoint): the command line's flags (the script's Args, checked by its validate_args, which raises
    ValueError, and memory_needs), or with --resume the run's own; refused in one line if unusable."""
    args, checkpoint = tyro.cli(Args), None
    for flag, value in (("run-dir", args.run_dir), ("resume", args.resume), ("exp-name", args.exp_name or "")):
        if value == "" or flag == "exp-name" and "/" in value:
            refuse(f"--{flag} must be {'a name without /' if flag == 'exp-name' else 'a directory'}, got {value!r}")
    if args.resume is not None:
        run_dir, path = args.resume, os.path.join(args.resume, "checkpoint.pt")
        if args.run_dir is not None and os.path.realpath(args.run_dir) != os.path.realpath(run_dir):
            refuse(f"--run-dir {args.run_dir} cannot be given beside --resume {run_dir}: a run continues in its own dir")
        if os.path.exists(path):
            try:  # a torn write, garbage, a file that unpickles to code, another script's or version's: all refused
                checkpoint = torch.load(path, map_location="cpu", weights_only=True)
                found = f"it is a checkpoint of {checkpoint.get('script')}, format {checkpoint.get('format')}"
            except Exception as error:
                checkpoint, found = None, f"{type(error).__name__}: it is damaged or not a checkpoint"
            if checkpoint is None or (checkpoint.get("script"), checkpoint.get("format")) != (SCRIPT, CHECKPOINT_FORMAT):
                refuse(f"{path} cannot be read as a checkpoint of {SCRIPT}, format {CHECKPOINT_FORMAT} ({found})")
        summary_path, metrics = os.path.join(run_dir, "summary.json"), os.path.join(run_dir, "metrics.jsonl")
        try:  # without a checkpoint (killed before the first, or kept without), a run is in its summary's flags
            summary, damage = json.load(open(summary_path)), f"not {SCRIPT}'s"
            summary = summary if isinstance(summary, dict) and isinstance(summary.get("args"), dict) else None
        except (OSError, ValueError) as error:
            summary, damage = None, "missing" if isinstance(error, FileNotFoundError) else f"damaged ({type(error).__name__})"
        if checkpoint and summary and summary.get("run_id") != checkpoint["run_id"]:  # a checkpoint copied from another
            refuse(f"{path} is not this run's: its run id is {checkpoint['run_id']}, {summary_path}'s {summary.get('run_id')}")
        try:  # TypeError: no summary, or another script's flags
            saved, completed = checkpoint["args"] if checkpoint else summary["args"], bool(summary) and summary["completed"]
            default = Args(**{**saved, "resume": run_dir, "run_dir": run_dir})
        except (TypeError, KeyError):
            refuse(f"--resume {run_dir}: no run of {SCRIPT} there (no checkpoint.pt, and its summary.json is {damage})")
        args = tyro.cli(Args, default=default)  # the command line's flags over the run's
        for name in sorted(set(saved) - {"resume", "run_dir", *SAFE_TO_CHANGE_ON_RESUME}):
            if getattr(args, name) != saved[name]:
                refuse(f"--{name.replace('_', '-')} cannot change on --resume (the run has {saved[name]!r}; see --help)")
        kept = open(metrics, "rb").read(checkpoint["metrics_bytes"]) if checkpoint and os.path.exists(metrics) else b""
        update = checkpoint and checkpoint["update"]  # the checkpoint covers the rows of updates 1 to this
        if checkpoint and len(kept) < checkpoint["metrics_bytes"]:
            refuse(f"{metrics} is shorter than at the checkpoint of update {update}: rows were lost; start over in a new dir")
        if checkpoint and hashlib.sha256(kept).hexdigest() != checkpoint["metrics_sha256"]:
            refuse(f"{metrics}: its first {update} rows are not those of the checkpoint (edited, or another run's checkpoint)")
        if checkpoint and summary is None:
            print(f"notice: {summary_path} is {damage}: rewritten from {path}", file=sys.stderr)
        if completed:  # never started over, nor touched: one line, exit code 0
            sys.exit(print(f"{run_dir} holds a completed run ({summary.get('updates')} updates): nothing to resume"))
    for name, value in dataclasses.asdict(args).items():
        if isinstance(value, float) and not math.isfinite(value):
            refuse(f"--{name.replace('_', '-')} must be a finite number, got {value}")
    if not 0 <= args.seed < 2**32:
        refuse(f"--seed must be in [0, 2**32), got {args.seed}")
    try:
        validate_args(args)
        needs, memory = memory_needs(args), os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except ValueError as error:  # the script's own reason, in one line
        refuse(str(error))
    if args.cuda and torch.cuda.is_available():  # the rollout lives on the GPU: the smaller memory bounds the run
        memory = min(memory, torch.cuda.mem_get_info()[1])
    if (need := sum(needs.values()) / 2**30) > memory / 2**30:
        refuse(f"{max(needs, key=needs.get)} needs about {need:.1f} GiB of memory; this machine has {memory / 2**30:.1f} GiB")
    return args, checkpoint


class Run(contextlib.AbstractContextManager):  # its __enter__ returns the Run
    """`with Run(...) as run:` around the loop, which calls run.log_update() every update and stops on stop_requested;
    leaving the block saves the last checkpoint and summary.json, whatever happened."""

    def __init__(self, args, checkpoint, run_name: str, description: dict, total_updates: int):
        # description: the summary's fields that name the run (env_id, num_tasks, the task length)
        self.args, self.description, self.total_updates, self.state, self.wandb = args, description, total_updates, None, None
        fresh = {"updates": 0, "global_step": 0, "cumulative_reward": 0.0, "last_return": 0.0, "last_scale": None}
        tasks = {"task_return_sum": [0.0] * description["num_tasks"], "task_return_count": [0] * description["num_tasks"]}
        self.stats = checkpoint["stats"] if checkpoint else {**fresh, **tasks, "wall_time_s": 0.0}
        self.checkpointed, self.wandb_run_id = (checkpoint["update"], checkpoint["wandb_run_id"]) if checkpoint else (0, None)
        self.run_id = checkpoint["run_id"] if checkpoint else os.urandom(8).hex()  # binds a checkpoint to its run's files
        describe = ["git", "-C", os.path.dirname(os.path.abspath(__file__)), "describe", "--always", "--dirty", "--abbrev=40"]
        git = shutil.which("git") and subprocess.run(describe + ["--exclude=*"], capture_output=True, text=True).stdout.strip()
        installed = {d.metadata["Name"].lower().replace("_", "-"): d.version for d in importlib.metadata.distributions()}
        clean = not git.endswith("-dirty") if git else None
        self.code = {"commit": git.removesuffix("-dirty") if git else None, "clean": clean, "python": sys.version.split()[0]}
        self.code["packages"] = {name: installed.get(name) for name in PACKAGES}
        cpu = None  # and the machine: one seed's floats can differ in their last digits between CPUs and thread counts
        with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
        self.code["machine"] = {"cpu": cpu, "cpu_capability": torch.backends.cpu.get_cpu_capability()}
        self.code["machine"]["torch_threads"] = torch.get_num_threads()
        try:
            os.makedirs(args.run_dir or "runs", exist_ok=True)
            if args.run_dir is None:  # a dir of its own, even for two identical commands in one second
                args.run_dir = tempfile.mkdtemp(prefix=run_name + "-", dir="runs")
            self.dir, self.path = args.run_dir, {name: os.path.join(args.run_dir, name) for name in RUN_FILES}
            self.lock = os.open(self.dir, os.O_RDONLY)  # held until this process ends, however it ends
            fcntl.flock(self.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if not args.resume and any(os.path.exists(path) for path in self.path.values()):
                refuse(f"{self.dir} already holds a run; continue it with --resume {self.dir} or pick another --run-dir")
            if args.track:  # the run's own W&B run when resumed (or `wandb agent`'s); before the run's files, so that
                import wandb  # a failed start (no login: W&B's own error) leaves no run behind

                self.wandb = wandb.init(
                    project=args.wandb_project_name,
                    entity=args.wandb_entity,
                    dir=self.dir,
                    name=os.path.basename(os.path.normpath(self.dir)),
                    config=dataclasses.asdict(args),
                    resume="allow",
                    id=os.environ.get("WANDB_RUN_ID", self.wandb_run_id),
                )
                self.wandb_run_id = self.wandb.id
            with open(self.path["metrics.jsonl"], "ab") as f:
                f.truncate(checkpoint["metrics_bytes"] if checkpoint else 0)  # rows past the checkpoint: redone
            with open(self.path["metrics.jsonl"], "rb") as f:  # of the rows kept; each row written adds to it
                self.metrics_digest = hashlib.file_digest(f, "sha256")
            self.save(checkpoint=False, completed=False)
        except BlockingIOError:  # the lock: another process runs in this dir
            refuse(f"{args.run_dir} is in use by another process")
        except OSError as error:  # a read-only or full disk, a path through a file
            refuse(f"cannot write the run's files in {args.run_dir or 'runs'}: {error.strerror or error}")
        if args.resume and checkpoint:
            print(f"notice: resuming {self.dir} after update {self.checkpointed}", file=sys.stderr)
        elif args.resume:
            print(f"notice: {self.dir} has no checkpoint yet: starting the run over from update 1", file=sys.stderr)
        self.next_update, self.exit_code, self.stop_requested = self.stats["updates"] + 1, 0, 0
        print(f"{SCRIPT}: updates {self.next_update}-{total_updates}, outputs in {self.dir}", flush=True)
        self.started, self.wall_time_before, self.clock, self.last_print = time.time(), self.stats["wall_time_s"], None, 0
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self.request_stop)

    def request_stop(self, signum, frame):
        if self.stop_requested:  # a second signal stops at once
            raise KeyboardInterrupt
        self.stop_requested = signum
        print(f"\nnotice: {signal.Signals(signum).name}: stopping after this update (again to stop now)", file=sys.stderr)

    def restore_rng(self, checkpoint: dict) -> None:  # torch's generators: the scripts draw from no other global one
        torch.set_rng_state(checkpoint["rng"]["torch"])
        torch.cuda.set_rng_state_all(checkpoint["rng"]["cuda"] or [])  # none saved by a run that never used CUDA

    def log_update(self, task: int, steps: int, episode_returns: list, scale, fields: dict, state, label="") -> None:
        """A metrics row (episode_return: the mean over the episodes that ended in the rollout); a checkpoint when due."""
        stats, now, self.state = json.loads(json.dumps(self.stats)), time.time(), state  # self.stats once the row is written
        stats["updates"], stats["global_step"], stats["last_scale"] = stats["updates"] + 1, stats["global_step"] + steps, scale
        if episode_returns:  # else the last return counts again in cumulative_reward (the paper's metric)
            stats["last_return"] = sum(episode_returns) / len(episode_returns)
            stats["task_return_sum"][task] += stats["last_return"]
            stats["task_return_count"][task] += 1
        stats["cumulative_reward"] += stats["last_return"]
        stats["wall_time_s"] = self.wall_time_before + now - self.started
        self.clock = self.clock or (now, stats["global_step"])  # speed counts from the session's first update on
        sps = int((stats["global_step"] - self.clock[1]) / (now - self.clock[0])) if now > self.clock[0] else None
        row = {"update": stats["updates"], "global_step": stats["global_step"], "task": task}
        row |= {"episode_return": stats["last_return"] if episode_returns else None, "episodes": len(episode_returns)}
        row |= {"scale": scale, "sps": sps, **fields}
        self.write("metrics.jsonl", line := (strict_json(row) + "\n").encode())
        self.metrics_digest.update(line)
        self.stats = stats  # once the row is written: the summary counts the rows written
        if self.wandb is not None:
            self.wandb.log({k: v for k, v in row.items() if not isinstance(v, list)}, step=stats["global_step"])
        if now - self.last_print >= 10 or stats["updates"] == self.total_updates:
            print(
                f"task {task} (of 0-{self.description['num_tasks'] - 1}) {label}update {stats['updates']}/"
                f"{self.total_updates} step {stats['global_step']} return {stats['last_return']:.1f} "
                f"S {'-' if scale is None else f'{scale:.4g}'} sps {sps or '-'}",
                flush=True,
            )
            self.last_print = now
        every = self.args.checkpoint_every  # periodic checkpoints; leaving the block saves the last one
        if every and stats["updates"] % every == 0 and stats["updates"] < self.total_updates and not self.stop_requested:
            self.save(checkpoint=True, completed=False)

    def save(self, checkpoint: bool, completed: bool) -> None:
        """summary.json (strict JSON), then a checkpoint if asked: a checkpoint that does not fit leaves the last one."""
        stats, buffer = self.stats, io.BytesIO()
        task_means = [s / n if n else None for s, n in zip(stats["task_return_sum"], stats["task_return_count"])]
        sps = int(stats["global_step"] / max(stats["wall_time_s"], 1e-9))
        summary = {"script": SCRIPT, "run_id": self.run_id, **self.description}  # run_id: its checkpoint's too
        summary |= {"optimizer": self.args.optimizer, "seed": self.args.seed}
        summary |= {"updates": stats["updates"], "total_timesteps": stats["global_step"], "completed": completed}
        summary |= {"cumulative_reward": stats["cumulative_reward"], "task_mean_return": task_means}
        summary |= {"final_scale": stats["last_scale"], "wall_time_s": stats["wall_time_s"], "sps": sps}
        summary |= {"code": self.code, "args": dataclasses.asdict(self.args)}
        self.write("summary.json", strict_json(summary, indent=2).encode())
        if checkpoint:  # with the length of metrics.jsonl, which a resume cuts back to
            cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None
            rng = {"torch": torch.get_rng_state(), "cuda": cuda}
            saved = {**self.state(), "script": SCRIPT, "format": CHECKPOINT_FORMAT, "update": stats["updates"], "stats": stats}
            saved |= {"args": dataclasses.asdict(self.args), "wandb_run_id": self.wandb_run_id, "rng": rng}
            saved |= {"run_id": self.run_id, "metrics_bytes": os.path.getsize(self.path["metrics.jsonl"])}
            saved["metrics_sha256"] = self.metrics_digest.hexdigest()  # of the rows it covers, checked on resume
            torch.save(saved, buffer)
            self.write("checkpoint.pt", buffer.getvalue())
            self.checkpointed = stats["updates"]

    def write(self, name: str, data: bytes) -> None:
        """A run file written whole (metrics.jsonl: appended to; the others: via a .tmp), or left as it was and an OSError."""
        path = self.path[name] if name == "metrics.jsonl" else self.path[name] + ".tmp"
        size = os.path.getsize(path) if name == "metrics.jsonl" else 0
        try:
            with open(path, "ab" if size else "wb") as f:  # "wb": a .tmp file, or an empty metrics.jsonl
                f.write(data)
            os.replace(path, self.path[name])
        except BaseException as error:  # a full disk, a file made read-only, a second Ctrl-C
            with contextlib.suppress(OSError):
                os.truncate(path, size) if path == self.path[name] else os.remove(path)
            raise OSError(error.errno, error.strerror, self.path[name]) if isinstance(error, OSError) else error

    def __exit__(self, error_type, error, traceback):
        """The last checkpoint (always when stopped early, none after an error), summary.json and one line."""
        completed = error_type is None and self.stats["updates"] == self.total_updates
        checkpoint = error_type is None and self.state is not None and (self.args.checkpoint_every or not completed)
        try:
            self.save(checkpoint, completed)
        except OSError as save_error:  # the summary is written first: it fits a disk that the checkpoint fills
            completed, error_type, error = False, error_type or OSError, error or save_error
        if self.wandb is not None:
            self.wandb.finish(exit_code=0 if error_type is None else 1)
        if completed:
            print(f"done: cumulative_reward {self.stats['cumulative_reward']:.1f}, outputs in {self.dir}")
            return True
        if error_type is not None and not issubclass(error_type, (OSError, KeyboardInterrupt, FloatingPointError)):
            return False  # a crash keeps its traceback
        stopped = error_type in (None, KeyboardInterrupt)  # by a signal: exit 128 + its number (130 Ctrl-C, 143 TERM)
        self.exit_code = 128 + (self.stop_requested or signal.SIGINT) if stopped else 1 + issubclass(error_type, OSError)
        what = f"error: {'stopped at once' if stopped else error}, in update {self.stats['updates'] + 1}"
        if error_type is None:
            what = f"interrupted after update {self.stats['updates']}"
        saved = f"the checkpoint of update {self.checkpointed}" if self.checkpointed else "no checkpoint yet"
        print(
            f"{what}/{self.total_updates}; {self.dir} holds its metrics and {saved}: continue with --resume {self.dir}",
            file=sys.stderr,
        )
        return True


# End of the run bookkeeping. =====================================================================

if __name__ == "__main__":
    main()
