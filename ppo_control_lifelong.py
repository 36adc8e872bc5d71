"""Lifelong PPO on Gym Control (CartPole-v1, Acrobot-v1, LunarLander-v3, MountainCar-v0), with Adam, TRAC or Mechanic.

The paper's control protocol and its reference code's PPO: a task shifts every observation by a constant
offset; an update plays whole episodes side by side and learns from their discounted reward-to-go.
"""

import copy
import dataclasses
import math
import os
import signal
import sys
import time
from typing import Literal, Optional

# Ctrl-C before the run's own handlers are in place (importing, parsing, starting W&B): one line and exit code 130
signal.signal(signal.SIGINT, lambda signum, frame: sys.exit(print("\ninterrupted while starting", file=sys.stderr) or 130))

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

from trac import MAX_ERFI_ARG, TRAC


@dataclasses.dataclass
class Args:
    # Experiment
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the default run dir)"""
    seed: int = 1
    """seed of the experiment: networks, sampling, environments and the task schedule"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """use CUDA when present (falls back to CPU with a notice)"""
    track: bool = False
    """log every update to Weights & Biases too (the run dir's files are always written)"""
    wandb_project_name: str = "trac-lifelong"
    """the Weights & Biases project"""
    wandb_entity: Optional[str] = None
    """the Weights & Biases entity (team)"""

    # Lifelong schedule
    env_id: str = "CartPole-v1"
    """the environment: CartPole-v1, Acrobot-v1, LunarLander-v3 or MountainCar-v0 (C-CHAIN's TRAC failure)"""
    num_tasks: int = 10
    """the number of tasks (pieces of the lifelong schedule)"""
    updates_per_task: int = 200
    """PPO updates per task"""
    shift: Literal["observation", "gravity", "none"] = "observation"
    """what changes between tasks: a constant observation offset, CartPole's gravity, or nothing"""
    shift_scale: float = 2.0
    """observation shift: std of the normal offsets, or half-width of the uniform ones"""
    shift_distribution: Literal["normal", "uniform"] = "normal"
    """observation shift: offsets ~ Normal(0, scale) (the reference code) or U(-scale, scale)"""

    # Optimizer
    optimizer: Literal["adam", "trac", "mechanic", "trac-official"] = "trac"
    """adam: Adam alone; trac: TRAC wrapping the same Adam; mechanic: Mechanic wrapping it; trac-official: the authors' TRAC"""
    learning_rate: float = 0.01
    """Adam's learning rate, alone or inside any --optimizer (constant, no end to anneal to); 0 with adam: a frozen policy"""
    adam_eps: float = 1e-8
    """Adam's epsilon, alone or inside any --optimizer"""
    warmstart_updates: int = 0
    """with trac: plain Adam for this many updates, then TRAC(the same Adam) from the weights reached"""
    mechanic_store_delta: bool = False
    """with mechanic: store the base displacement (store_delta=True) instead of recovering it as (x - ref)/(sum s + eps)"""
    trac_betas: str = "0.9,0.99,0.999,0.9999,0.99999,0.999999"
    """with trac or trac-official: the tuners' discount factors, comma-separated, each in [0, 1)"""
    trac_eps: float = 1e-8
    """with trac or trac-official: the tuners' eps (their output's scale and their denominator's guard)"""
    trac_recover_base: bool = False
    """with trac: each step, recover the base iterate as (theta - theta_ref) / (S + eps), as the authors' TRAC does"""
    trac_sigma_init: float = 0.0
    """with trac: the tuners' sigma at the start (0, the paper's; the authors' TRAC starts it at 1e-8)"""
    trac_float32_erfi: bool = False
    """with trac: the tuners' erfi through the authors' float32 approximation, not scipy's float64 one"""

    # PPO
    num_envs: int = 2
    """environments run side by side; in episode mode, the episodes collected per update"""
    num_steps: int = 0
    """steps per env per rollout; 0: episode mode (each update plays one whole episode per env)"""
    max_episode_steps: int = 400
    """episodes are cut (truncated, not terminated) after this many steps"""
    minibatch_size: int = 32
    """minibatch size (the batch varies with episode lengths; the last minibatch may be smaller)"""
    update_epochs: int = 5
    """epochs over each batch"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """lambda of generalized advantage estimation"""
    value_target: Literal["reward-to-go", "lambda-return"] = "reward-to-go"
    """the value loss's target: the discounted reward-to-go within the rollout (the reference code) or GAE's lambda-return"""
    reward_scale: float = 0.05
    """rewards are multiplied by this for learning (1/20, the reference code); returns are reported unscaled"""
    clip_coef: float = 0.2
    """PPO's ratio clip (also the value clip with --clip-vloss)"""
    clip_vloss: bool = False
    """use PPO's clipped value loss"""
    norm_adv: bool = True
    """normalize advantages over each update's batch"""
    ent_coef: float = 0.01
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.0
    """global gradient norm clip; 0 disables clipping"""

    # Baselines
    activation: Literal["leaky_relu", "relu", "crelu"] = "leaky_relu"
    """hidden activation: LeakyReLU(0.1) (the reference code), ReLU, or CReLU [relu(x), relu(-x)] on 64-unit layers"""
    layer_norm: bool = False
    """LayerNorm before each hidden activation"""
    l2_init_coef: float = 0.0
    """add coef * sum ||theta - theta_init||^2 to the loss (theta_init: the weights the trained networks started from)"""
    weight_decay: float = 0.0
    """decoupled weight decay (AdamW; TRAC(AdamW) with trac)"""
    reset_on_shift: bool = False
    """privileged: re-initialize networks and optimizer (TRAC's reference point included) at every task start"""
    plasticity_injection: bool = False
    """at every task start after the first, freeze the networks and add fresh copies whose output starts at zero"""

    # Run bookkeeping
    run_dir: Optional[str] = None
    """where metrics.jsonl, summary.json and checkpoint.pt go; default runs/<run name>"""
    checkpoint_every: int = 100
    """save a checkpoint (and summary.json) every N updates; 0: only when stopped early"""
    resume: Optional[str] = None
    """continue the run in this run dir with its own flags (only --cuda, --track, W&B names, --checkpoint-every may change)"""


ENV_IDS = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3", "MountainCar-v0")
HIDDEN_WIDTH = 128
NUM_HIDDEN_LAYERS = 3
CARTPOLE_GRAVITY = 9.8


def validate_args(args: Args) -> None:
    """A ValueError, its message one line, for flags that cannot make a run (parse_cli refuses them with it)."""
    if args.env_id not in ENV_IDS:
        raise ValueError(f"unknown --env-id {args.env_id!r}; choose one of {', '.join(ENV_IDS)}")
    for rule, holds, names in (  # before the checks below, which divide by some of these
        (
            "at least 1",
            lambda value: value >= 1,
            ("num_tasks", "updates_per_task", "num_envs", "max_episode_steps", "minibatch_size", "update_epochs"),
        ),
        (
            "non-negative",
            lambda value: value >= 0,
            (
                "num_steps",
                "checkpoint_every",
                "warmstart_updates",
                "ent_coef",
                "vf_coef",
                "max_grad_norm",
                "shift_scale",
                "l2_init_coef",
                "weight_decay",
                "learning_rate",
            ),
        ),
        ("positive", lambda value: value > 0, ("adam_eps", "clip_coef", "reward_scale", "trac_eps")),
    ):
        for name in names:
            if not holds(getattr(args, name)):
                raise ValueError(f"--{name.replace('_', '-')} must be {rule}, got {getattr(args, name)}")
    if not 0 < args.gamma <= 1 or not 0 <= args.gae_lambda <= 1:
        raise ValueError(f"--gamma must be in (0, 1] and --gae-lambda in [0, 1], got {args.gamma} and {args.gae_lambda}")
    if args.shift_scale > 1e30:  # a draw 1e8 times the scale would still fit float32, whose largest number is 3.4e38
        raise ValueError(f"--shift-scale must be at most 1e30 (the observations are float32), got {args.shift_scale}")
    if args.shift == "gravity" and args.env_id != "CartPole-v1":
        raise ValueError(f"--shift gravity needs --env-id CartPole-v1, got {args.env_id}")
    if args.learning_rate == 0 and args.optimizer != "adam":
        raise ValueError(f"--learning-rate 0 (a frozen initial policy) needs --optimizer adam, got {args.optimizer}")
    if not parse_betas(args.trac_betas) or not all(0 <= beta < 1 for beta in parse_betas(args.trac_betas)):
        raise ValueError(f"--trac-betas must be comma-separated numbers in [0, 1), got {args.trac_betas!r}")
    uses_trac = args.optimizer in ("trac", "trac-official")
    if not math.isfinite(args.trac_sigma_init):
        raise ValueError(f"--trac-sigma-init must be finite, got {args.trac_sigma_init}")
    for name in ("trac_recover_base", "trac_sigma_init", "trac_float32_erfi"):  # the authors' departures, in ours
        if getattr(args, name) != getattr(Args, name) and args.optimizer != "trac":
            raise ValueError(f"--{name.replace('_', '-')} needs --optimizer trac, got {args.optimizer}")
    if args.trac_recover_base and not args.trac_sigma_init > 0:  # S_1 = 0, so theta_1 - theta_ref = 0 is all it recovers
        raise ValueError("--trac-recover-base needs --trac-sigma-init above 0: from 0, S and the base iterate stay at 0")
    for name in ("trac_betas", "trac_eps"):
        if getattr(args, name) != getattr(Args, name) and not uses_trac:
            raise ValueError(f"--{name.replace('_', '-')} needs --optimizer trac or trac-official, got {args.optimizer}")
    if args.warmstart_updates > 0 and args.optimizer == "trac-official":
        raise ValueError(
            "--warmstart-updates cannot go with --optimizer trac-official: the authors' TRAC is an Adam subclass "
            "built from the parameters, and cannot wrap the Adam that warmed up"
        )
    if args.warmstart_updates > 0 and args.optimizer != "trac":
        raise ValueError("--warmstart-updates needs --optimizer trac (it is Adam first, then TRAC)")
    if args.mechanic_store_delta and args.optimizer != "mechanic":  # flags that would do nothing
        raise ValueError(f"--mechanic-store-delta needs --optimizer mechanic (got {args.optimizer})")
    for name, default in (("shift_scale", 2.0), ("shift_distribution", "normal")):
        if getattr(args, name) != default and args.shift != "observation":
            raise ValueError(f"--{name.replace('_', '-')} needs --shift observation (got --shift {args.shift})")
    total_updates = args.num_tasks * args.updates_per_task
    if args.warmstart_updates >= total_updates:
        raise ValueError(
            f"--warmstart-updates {args.warmstart_updates} leaves no update for TRAC (the run has {total_updates})"
        )
    if args.reset_on_shift and args.plasticity_injection:
        raise ValueError("--reset-on-shift and --plasticity-injection are alternatives; pick one")


def memory_needs(args: Args) -> dict:
    """{the flags behind a size: about the bytes it needs}, for a refusal before a run that cannot fit."""
    # A LunarLander env holds ~100 KiB (CartPole, Acrobot, MountainCar 3-4), a rollout row of one env ~100 bytes, kept a
    # few times over by the update, a task's offsets and counters 1 KiB.
    horizon, horizon_flag = (
        (args.num_steps, "--num-steps") if args.num_steps else (args.max_episode_steps, "--max-episode-steps")
    )
    return {
        f"--num-envs {args.num_envs}": args.num_envs * 200 * 2**10,
        f"--num-envs {args.num_envs} x {horizon_flag} {horizon}": args.num_envs * horizon * 1000,
        f"--num-tasks {args.num_tasks}": args.num_tasks * 2**10,
    }


def parse_betas(text: str) -> tuple:
    """--trac-betas "0.9,0.99" -> (0.9, 0.99); () when it is not a list of numbers."""
    try:
        return tuple(float(beta) for beta in text.split(","))
    except ValueError:
        return ()


def draw_task_shifts(args: Args, obs_dim: int):
    """Every task's shift, from a generator of its own: the schedule depends on the seed alone. Task 0 is unshifted."""
    rng = np.random.default_rng(args.seed)
    obs_offsets, gravities = np.zeros((args.num_tasks, obs_dim)), np.full(args.num_tasks, CARTPOLE_GRAVITY)
    size, scale = (args.num_tasks - 1, obs_dim), args.shift_scale
    if args.shift == "observation":
        normal = args.shift_distribution == "normal"
        obs_offsets[1:] = rng.normal(0.0, scale, size) if normal else rng.uniform(-scale, scale, size)
    elif args.shift == "gravity":
        # our choice, as the appendix's code is not public: x10, /10, x10, ..., each times 1 + 0.1 * Normal(0, 1)
        for task in range(1, args.num_tasks):
            gravities[task] = CARTPOLE_GRAVITY * (10.0, 0.1)[(task - 1) % 2] * (1.0 + 0.1 * rng.standard_normal())
    return obs_offsets, gravities


class CReLU(nn.Module):
    def forward(self, x):
        return torch.cat([torch.relu(x), torch.relu(-x)], dim=-1)


def make_mlp(in_dim: int, out_dim: int, args: Args) -> nn.Sequential:
    # CReLU doubles its input's width: halved linear layers keep every hidden output HIDDEN_WIDTH wide
    pre_width = HIDDEN_WIDTH // 2 if args.activation == "crelu" else HIDDEN_WIDTH
    activation = {"leaky_relu": lambda: nn.LeakyReLU(0.1), "relu": nn.ReLU, "crelu": CReLU}[args.activation]
    layers = []
    for width in [in_dim] + [HIDDEN_WIDTH] * (NUM_HIDDEN_LAYERS - 1):
        layers.append(nn.Linear(width, pre_width))
        if args.layer_norm:
            layers.append(nn.LayerNorm(pre_width))
        layers.append(activation())
    return nn.Sequential(*layers, nn.Linear(HIDDEN_WIDTH, out_dim))


class InjectedNetwork(nn.Module):
    """Plasticity injection: frozen(x) + fresh(x) - fresh_at_init(x), frozen(x) at first; only `fresh` trains."""

    def __init__(self, frozen: nn.Module, fresh: nn.Module):
        super().__init__()
        self.frozen = frozen.requires_grad_(False)
        self.fresh, self.fresh_at_init = fresh, copy.deepcopy(fresh).requires_grad_(False)

    def forward(self, x):
        return self.frozen(x) - self.fresh_at_init(x) + self.fresh(x)


def nonfinite_logits(inputs: torch.Tensor, agent: nn.Module) -> FloatingPointError:
    """The error for logits that are not finite (the weights are, checked after each update): an input past float32's
    range (not the updates' fault), or weights that the updates grew until the forward pass overflows."""
    if not torch.isfinite(inputs.float()).all():
        return FloatingPointError("the observations are not finite in float32 (they overflow it: not the updates' fault)")
    largest = max(float(weight.detach().abs().max()) for weight in agent.parameters())
    return FloatingPointError(f"the policy's logits are not finite (the updates diverged: a weight reached {largest:.3g})")


class Agent(nn.Module):
    """Separate policy (logits of a categorical) and value networks, as the reference code."""

    def __init__(self, obs_dim: int, num_actions: int, args: Args):
        super().__init__()
        self.policy, self.value = make_mlp(obs_dim, num_actions, args), make_mlp(obs_dim, 1, args)

    def inject_plasticity(self, obs_dim: int, num_actions: int, args: Args) -> "Agent":
        self.policy = InjectedNetwork(self.policy, make_mlp(obs_dim, num_actions, args))
        self.value = InjectedNetwork(self.value, make_mlp(obs_dim, 1, args))
        return self

    def trainable_parameters(self):
        return [p for p in self.parameters() if p.requires_grad]


def make_optimizer(agent: Agent, args: Args, use_trac: bool, warmed_up=None):
    """The optimizer of the agent's trainable parameters: Adam (AdamW with weight decay), Mechanic or the authors' TRAC
    around it, or with use_trac our TRAC around it; at the end of a warm start, our TRAC around `warmed_up`, the Adam that
    warmed up."""
    if warmed_up is not None:
        return our_trac(warmed_up, args)
    # fused: torch's CPU default made Adam's step dearer than the passes (CartPole: 1.9 ms, foreach 1.4, fused 0.5)
    adam_class = torch.optim.AdamW if args.weight_decay > 0 else torch.optim.Adam
    if args.optimizer == "mechanic":  # with its authors' defaults
        from mechanic_pytorch import mechanize

        adam_class = mechanize(adam_class, store_delta=args.mechanic_store_delta)
    if args.optimizer == "trac-official":
        adam_class = official_trac(adam_class, parse_betas(args.trac_betas), args.trac_eps)
    base = adam_class(
        agent.trainable_parameters(), lr=args.learning_rate, eps=args.adam_eps, weight_decay=args.weight_decay, fused=True
    )
    return our_trac(base, args) if use_trac else base


def our_trac(base, args: Args) -> TRAC:
    """trac.py's TRAC around `base`, or, with any of --trac-recover-base, --trac-sigma-init, --trac-float32-erfi, the
    variant after main() with those of the authors' departures switched on."""
    if args.trac_recover_base or args.trac_sigma_init != 0 or args.trac_float32_erfi:
        return TRACWithPackageDepartures(base, args)
    return TRAC(base, betas=parse_betas(args.trac_betas), eps=args.trac_eps)


# The two baseline packages, Mechanic and the authors' TRAC: the class make_optimizer builds for the latter, the S that
# either logs, their state in a checkpoint. A fork that keeps adam and trac alone deletes this section and the two
# package branches of make_optimizer.
def official_trac(adam_class, betas: tuple, eps: float):
    """The authors' TRAC (trac-optimizer 0.0.2, as published), which subclasses the Adam class; its per-step log
    goes to /dev/null, and `clipped_steps` counts the steps after which its S was <= 0 (the weights at theta_ref)."""
    from trac_optimizer import start_trac

    class OfficialTRAC(start_trac(os.devnull, adam_class, betas=betas, s_prev=eps, eps=eps)):
        clipped_steps = 0

        def step(self):
            result = super().step()
            self.clipped_steps += float(self.state["_trac"]["s"].sum()) <= 0
            return result

    return OfficialTRAC


def scale_and_clips(optimizer) -> tuple:
    """(S, the steps so far whose S was clipped at 0) of either TRAC; (sum of s, None) of Mechanic; Adam: (None, None)."""
    if isinstance(optimizer, TRAC):
        return optimizer.scale, optimizer.clipped_steps
    if "_trac" in optimizer.state:  # the authors' TRAC, from its first step on
        return float(optimizer.state["_trac"]["s"].sum()), optimizer.clipped_steps
    if "_mechanic" in optimizer.state:  # from its first step on
        return float(optimizer.state["_mechanic"]["s"].sum()), None
    return None, None


# The packages' own state, each a dict keyed partly by Parameter objects (which a resumed process lacks): Mechanic's
# and the authors' TRAC's. The authors' step counts clipped steps on the object, saved beside.
PACKAGE_STATES = ("_mechanic", "_trac")


def optimizer_state(optimizer) -> dict:
    """state_dict(), with the packages' states saved by parameter position, and the authors' TRAC's clip count."""
    state, params = optimizer.state_dict(), [p for group in optimizer.param_groups for p in group["params"]]
    for key in PACKAGE_STATES:
        if key in optimizer.state:
            saved = state["state"].pop(key)
            state[key] = {k: v for k, v in saved.items() if not isinstance(k, torch.Tensor)}
            state[key]["per_parameter"] = [saved[p] for p in params]
    if "_trac" in optimizer.state:
        state["clipped_steps"] = optimizer.clipped_steps
    return state


def load_optimizer_state(optimizer, state: dict) -> None:
    # "mechanic": Mechanic's key in the checkpoints saved before the authors' TRAC joined it
    state = {("_mechanic" if k == "mechanic" else k): v for k, v in state.items()}
    optimizer.load_state_dict({k: v for k, v in state.items() if k not in (*PACKAGE_STATES, "clipped_steps")})
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for key in PACKAGE_STATES:
        if key in state:
            saved = {k: v for k, v in state[key].items() if k != "per_parameter"}
            optimizer.state[key] = {**saved, **dict(zip(params, state[key]["per_parameter"]))}
    if "clipped_steps" in state:
        optimizer.clipped_steps = state["clipped_steps"]


def compute_gae(rewards, values, next_values, terminated, dones, gamma, gae_lambda):
    """GAE over (time, env) arrays; V(s') is 0 for a terminal s', kept for a truncated one; `dones` cuts the sum."""
    deltas = rewards + gamma * next_values * (1.0 - terminated) - values
    advantages, carry = torch.zeros_like(deltas), torch.zeros_like(deltas[0])
    for t in reversed(range(len(deltas))):
        carry = deltas[t] + gamma * gae_lambda * (1.0 - dones[t]) * carry
        advantages[t] = carry
    return advantages


def discounted_reward_to_go(rewards, next_values, terminated, dones, gamma):
    """The reference code's value target: discounted rewards to the episode's end, plus V(s') where it was cut."""
    returns, carry = torch.zeros_like(rewards), next_values[-1] * (1.0 - terminated[-1])  # the rollout's end is a cut
    for t in reversed(range(len(rewards))):
        bootstrap = next_values[t] * (1.0 - terminated[t])
        carry = rewards[t] + gamma * torch.where(dones[t] > 0, bootstrap, carry)
        returns[t] = carry
    return returns


def main():
    args, checkpoint = parse_cli(Args, validate_args, memory_needs)
    torch.manual_seed(args.seed)  # the one global generator the run draws from: envs and tasks have their own
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.cuda and not torch.cuda.is_available():
        print("notice: CUDA not available, running on CPU", file=sys.stderr)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    if device.type == "cpu":
        # Far too small for intra-op threads: a rollout forward pass took 650 us with torch's
        # default 2 threads on a busy 2-core machine, and 60 us with 1.
        torch.set_num_threads(1)

    total_updates = args.num_tasks * args.updates_per_task
    run_name = f"{args.env_id}__{args.exp_name}__{args.optimizer}__{args.seed}__{int(time.time())}"
    description = {
        "env_id": args.env_id,
        "num_tasks": args.num_tasks,
        "updates_per_task": args.updates_per_task,
        "steps_per_task": None,
    }  # episode-based updates: no fixed step count
    with Run(args, checkpoint, run_name, description, total_updates) as run:
        # env setup: plain envs stepped one by one (in episode mode an env idles once its episode is over)
        envs = [
            gym.wrappers.RecordEpisodeStatistics(gym.make(args.env_id, max_episode_steps=args.max_episode_steps))
            for _ in range(args.num_envs)
        ]
        obs_dim, num_actions = envs[0].observation_space.shape[0], envs[0].action_space.n
        obs_offsets, gravities = draw_task_shifts(args, obs_dim)

        agent = Agent(obs_dim, num_actions, args).to(device)
        trac_active = args.optimizer == "trac" and args.warmstart_updates == 0
        if checkpoint is not None:  # rebuild the architecture the checkpoint was saved with, then load it
            for _ in range((checkpoint["update"] - 1) // args.updates_per_task if args.plasticity_injection else 0):
                agent.inject_plasticity(obs_dim, num_actions, args).to(device)
            agent.load_state_dict(checkpoint["agent"])
            trac_active = checkpoint["trac_active"]
        optimizer = make_optimizer(agent, args, trac_active)
        # the weights the trained networks were initialized with: L2-init's reference and distance_from_init's (new ones
        # at each --reset-on-shift and --plasticity-injection: the fresh networks' initial weights)
        l2_init_reference = [p.detach().clone() for p in agent.trainable_parameters()]
        if checkpoint is not None:
            load_optimizer_state(optimizer, checkpoint["optimizer"])
            l2_init_reference = [t.to(device) for t in checkpoint["l2_init_reference"]]
            run.restore_rng(checkpoint)

        def checkpoint_state():
            return {
                "agent": agent.state_dict(),
                "optimizer": optimizer_state(optimizer),
                "trac_active": trac_active,
                "l2_init_reference": l2_init_reference,
            }

        # rollout storage, (time, env) first; in episode mode rows past an env's episode are stale (`valid` drops them)
        horizon = args.num_steps or args.max_episode_steps
        obs_buf = np.zeros((horizon, args.num_envs, obs_dim), dtype=np.float32)
        next_obs_buf = np.zeros((horizon, args.num_envs, obs_dim), dtype=np.float32)
        actions_buf = np.zeros((horizon, args.num_envs), dtype=np.int64)
        logprobs_buf = np.zeros((horizon, args.num_envs), dtype=np.float32)
        rewards_buf = np.zeros((horizon, args.num_envs), dtype=np.float32)
        terminated_buf = np.zeros((horizon, args.num_envs), dtype=np.float32)
        dones_buf = np.zeros((horizon, args.num_envs), dtype=np.float32)
        raw_obs_now = np.zeros((args.num_envs, obs_dim), dtype=np.float32)  # before the task's offset
        for update in range(run.next_update, total_updates + 1):
            task = (update - 1) // args.updates_per_task
            task_starts = (update - 1) % args.updates_per_task == 0
            if task_starts and task > 0 and (args.reset_on_shift or args.plasticity_injection):
                agent = (
                    Agent(obs_dim, num_actions, args)
                    if args.reset_on_shift
                    else agent.inject_plasticity(obs_dim, num_actions, args)
                ).to(device)
                optimizer = make_optimizer(agent, args, trac_active)
                l2_init_reference = [p.detach().clone() for p in agent.trainable_parameters()]
            if args.optimizer == "trac" and not trac_active and update > args.warmstart_updates:
                optimizer = make_optimizer(agent, args, True, warmed_up=optimizer)  # from the weights reached
                trac_active = True
            if args.shift == "gravity":  # set every update, since a resumed run may start mid-task
                for env in envs:
                    env.unwrapped.gravity = float(gravities[task])

            # rollout: one policy pass for all envs per step. Episodes are seeded by (seed, update, env), so a resumed
            # episode-mode run replays them (the scripts seed envs three ways: one way would change every committed run)
            if args.num_steps == 0 or update == run.next_update:
                for i, env in enumerate(envs):
                    episode_seed = np.random.SeedSequence([args.seed, update, i]).generate_state(1)[0]
                    raw_obs_now[i], _ = env.reset(seed=int(episode_seed))
            active, lengths, finished_returns = np.ones(args.num_envs, dtype=bool), np.full(args.num_envs, horizon), []
            with torch.inference_mode():
                for step in range(horizon):
                    obs_buf[step] = raw_obs_now + obs_offsets[task]
                    logprobs = torch.log_softmax(agent.policy(torch.from_numpy(obs_buf[step]).to(device)), dim=-1)
                    if not torch.isfinite(logprobs).all():  # on CUDA, multinomial would die with a device-side assert
                        raise nonfinite_logits(torch.from_numpy(obs_buf[step]), agent)
                    actions = torch.multinomial(logprobs.exp(), 1)
                    logprobs_buf[step] = logprobs.gather(1, actions)[:, 0].cpu().numpy()
                    actions_buf[step] = actions[:, 0].cpu().numpy()
                    for i in np.flatnonzero(active):
                        raw_obs, reward, terminated, truncated, info = envs[i].step(actions_buf[step, i])
                        next_obs_buf[step, i], rewards_buf[step, i] = raw_obs + obs_offsets[task], reward
                        terminated_buf[step, i], dones_buf[step, i] = terminated, terminated or truncated
                        if terminated or truncated:
                            finished_returns.append(float(info["episode"]["r"]))
                            if args.num_steps == 0:  # episode mode: the env idles until the next update
                                active[i], lengths[i] = False, step + 1
                                continue
                            raw_obs, _ = envs[i].reset()
                        raw_obs_now[i] = raw_obs
                    if not active.any():
                        break
            num_rows = step + 1

            # bootstrap value: advantages and value targets, all values in one pass after the rollout
            def rows(buf):  # the rollout's rows of a buffer, on the device
                return torch.from_numpy(buf[:num_rows]).to(device)

            obs, next_obs, actions, logprobs = rows(obs_buf), rows(next_obs_buf), rows(actions_buf), rows(logprobs_buf)
            rewards, terminated, dones = rows(rewards_buf), rows(terminated_buf), rows(dones_buf)
            with torch.no_grad():
                values, next_values = agent.value(obs).squeeze(-1), agent.value(next_obs).squeeze(-1)
                rewards = rewards * args.reward_scale
                advantages = compute_gae(rewards, values, next_values, terminated, dones, args.gamma, args.gae_lambda)
                returns = (
                    discounted_reward_to_go(rewards, next_values, terminated, dones, args.gamma)
                    if args.value_target == "reward-to-go"
                    else advantages + values
                )
            valid = torch.from_numpy(np.arange(num_rows)[:, None] < lengths[None, :]).to(device)
            b_obs, b_actions, b_logprobs = obs[valid], actions[valid], logprobs[valid]
            b_advantages, b_returns, b_values = advantages[valid], returns[valid], values[valid]
            batch_size = len(b_obs)
            if args.norm_adv:  # with 1e-5, as the reference code
                b_advantages = (b_advantages - b_advantages.mean()) / (b_advantages.std(correction=0) + 1e-5)

            # optimize the policy and value networks; `logged` names what metrics.jsonl and W&B get (update means)
            update_start = time.perf_counter()
            trainable, clips_before = agent.trainable_parameters(), scale_and_clips(optimizer)[1]
            logged_sums, num_minibatches = 0, 0
            for epoch in range(args.update_epochs):
                permutation = torch.randperm(batch_size, device=device)
                for start in range(0, batch_size, args.minibatch_size):
                    mb = permutation[start : start + args.minibatch_size]
                    log_probs = torch.log_softmax(agent.policy(b_obs[mb]), dim=-1)
                    new_logprob = log_probs.gather(1, b_actions[mb, None])[:, 0]
                    entropy = -(log_probs.exp() * log_probs).sum(-1)
                    new_value = agent.value(b_obs[mb]).squeeze(-1)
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
                    # no 0.5 before the squared error, unlike the vision scripts: the reference code puts it in vf_coef
                    if args.clip_vloss:
                        v_clipped = b_values[mb] + torch.clamp(new_value - b_values[mb], -args.clip_coef, args.clip_coef)
                        v_loss = torch.max((new_value - b_returns[mb]) ** 2, (v_clipped - b_returns[mb]) ** 2).mean()
                    else:
                        v_loss = ((new_value - b_returns[mb]) ** 2).mean()
                    entropy_loss = entropy.mean()
                    loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss
                    if args.l2_init_coef > 0:  # L2-init: pulled towards the weights the optimizer was built at
                        loss = loss + args.l2_init_coef * sum(
                            ((p - p0) ** 2).sum() for p, p0 in zip(trainable, l2_init_reference)
                        )

                    optimizer.zero_grad()
                    loss.backward()
                    if args.max_grad_norm > 0:  # it returns the norm before clipping
                        grad_norm = nn.utils.clip_grad_norm_(trainable, args.max_grad_norm)
                    else:
                        grad_norm = nn.utils.get_total_norm([p.grad for p in trainable if p.grad is not None])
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
                    num_minibatches += 1
            logged_means = dict(zip(logged, (logged_sums / num_minibatches).tolist()))  # one host sync
            update_time = time.perf_counter() - update_start
            if not all(param.isfinite().all() for param in agent.parameters()):  # before a checkpoint keeps them
                raise FloatingPointError("the weights are not finite (the updates diverged)")

            # log: one metrics.jsonl row (add a field here to log it)
            diagnostics_start = time.perf_counter()  # after the update: the networks that train (with
            # --plasticity-injection the fresh ones), on the rollout's every k-th step of the envs still playing
            k, trained = -(-batch_size // DIAGNOSTIC_ROWS), {"_policy": agent.policy, "_value": agent.value}
            networks = {suffix: getattr(network, "fresh", network) for suffix, network in trained.items()}
            sample = obs[::k][valid[::k]][:DIAGNOSTIC_ROWS]
            diagnostics = plasticity_diagnostics(networks, sample, trainable, l2_init_reference)
            diagnostics_time = time.perf_counter() - diagnostics_start
            fields = {
                "batch_size": batch_size,
                **logged_means,
                **diagnostics,
                "learning_rate": optimizer.param_groups[0]["lr"],
                "nonfinite_steps": optimizer.nonfinite_steps if isinstance(optimizer, TRAC) else None,
                "update_time_s": update_time,
                "diagnostics_time_s": diagnostics_time,
            }
            scale, clips = scale_and_clips(optimizer)  # TRAC's S, Mechanic's sum of s; None for plain Adam
            fields["scale_clips"] = None if clips is None else clips - (clips_before or 0)
            if task_starts and args.shift == "observation":
                fields["obs_offset"] = obs_offsets[task].tolist()
            if task_starts and args.shift == "gravity":
                fields["gravity"] = float(gravities[task])
            run.log_update(task, batch_size, finished_returns, scale, fields, checkpoint_state)
            if run.stop_requested:
                break
        for env in envs:
            env.close()
    sys.exit(run.exit_code)


# The authors' TRAC's departures from ours, switched on one at a time in ours by --trac-recover-base, --trac-sigma-init
# and --trac-float32-erfi: a study of which of them moves a run to the package's outcome (issue 56), not part of PPO.
class TRACWithPackageDepartures(TRAC):
    """Our TRAC with any of the three ways the authors' TRAC (trac-optimizer 0.0.2) departs from it switched on, to test
    which of them moves a run's outcome (trac.py's docstring lists them): the base iterate recovered from the weights,
    sigma starting above 0, and erfi in float32. It reads TRAC's internals: a study, not an API."""

    def __init__(self, base, args: Args):
        self.recover_base, self.sigma_init, self.float32_erfi = args.trac_recover_base, args.trac_sigma_init, None
        if args.trac_float32_erfi:  # the package's approximation, and step 3's constant eps / erfi(1/sqrt 2) through it
            from trac_optimizer.trac import erfi as float32_erfi

            self.float32_erfi = float32_erfi
            self.float32_gain = args.trac_eps / float(float32_erfi(torch.tensor(1.0 / math.sqrt(2.0))))
        super().__init__(base, betas=parse_betas(args.trac_betas), eps=args.trac_eps)

    def reset_reference(self):
        super().reset_reference()
        self._sigma = [self.sigma_init] * len(self.betas)  # Alg. 2's sigma_j, from sigma_init instead of 0

    def step(self, closure=None):
        # the package's base iterate, from the weights: theta_base_t - theta_ref = (theta_t - theta_ref) / (S_t + eps), in
        # the weights' dtype; it shrinks the base iterate while S ~ eps, and a clip (theta_t = theta_ref) discards it
        if self.recover_base:
            denominator = self._scale + self.eps
            for block in self._blocks:
                torch.sub(block.theta, block.ref, out=block.delta)
                block.delta.div_(denominator) if denominator != 0 else block.delta.zero_()
                if block.base is not None:  # a base that steps a stored theta_base (weight decay) steps the recovered one
                    torch.add(block.ref, block.delta, out=block.base)
        return super().step(closure)

    def _update_tuners(self, h):
        super()._update_tuners(h)  # v and sigma in float64, as ours
        if self.float32_erfi is not None:  # step 3's outputs again, each erfi through the package's float32 approximation
            arguments = [
                min(max(sigma_j / (math.sqrt(2.0 * v_j) + self.eps), -MAX_ERFI_ARG), MAX_ERFI_ARG)
                for sigma_j, v_j in zip(self._sigma, self._v)
            ]  # clipped as ours: the package's erfi overflows near 9.57
            erfis = self.float32_erfi(torch.tensor(arguments, dtype=torch.float32))
            self._scale = self.float32_gain * float(erfis.double().sum())


# Plasticity diagnostics, which main() logs once per update, after it, on a fixed subsample of its batch: a plain
# pass through the layers under no_grad (no hooks, no random number drawn), so no other number of the run moves.
DORMANT_TAU = 0.025  # ReDo's threshold (Sokar et al. 2023), Plasticine's (2025) for ReLU networks
RANK_DELTA = 0.01  # srank's delta (Kumar et al. 2021)
DIAGNOSTIC_ROWS = 256  # the subsample: every k-th rollout step of every env, the least k that keeps at most this many
HIDDEN_ACTIVATIONS = (nn.LeakyReLU, nn.ReLU, CReLU)  # each MLP's 3 hidden layers of 128 units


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
