"""Three TRAC implementations on identical gradients: ours (trac.py), the authors' trac-optimizer 0.0.2 and
pytorch-optimizer's TRAC (4.1.0 tested), each wrapping torch's default Adam at the same lr, betas and eps.

    pip install -r benchmarks/requirements.txt   # trac-optimizer and pytorch-optimizer, for comparison only
    python benchmarks/trac_implementations.py [--synthetic-steps 1000] [--real-steps 500] [--every 100] [--json PATH]

Three gradient sequences:
- synthetic: an MLP (8-64-64-1) regressing sin(x . w) on 32 fixed points a step, w redrawn every --shift-every steps;
- quadratic: the same MLP's weights pulled to a minimum that jumps to the other side of theta_ref every --shift-every
  steps, which drives S to 0 (--synthetic-steps steps, as synthetic);
- real: the minibatches of a short ppo_control_lifelong.py run on --env-id (its networks, episode-mode rollouts,
  value targets and PPO loss at the script's default flags, the observation shift every --updates-per-task updates),
  driven by our TRAC.
Each is fed two ways. Closed loop: every implementation takes the gradient of the same minibatch losses at its own
weights. Open loop: the gradients our TRAC took in the closed loop, replayed to every implementation whatever its
weights, so that a difference is the implementations' arithmetic alone. In open loop ours runs beside them again with
the authors' departures switched on one at a time, as the control script's flags switch them on (the class its runs
use): the base iterate recovered as (theta - theta_ref)/(S + eps), sigma starting at 1e-8, trac-optimizer's float32
erfi. Last, the state_dict round
trip: k steps, state_dict() through torch.save and torch.load(weights_only=True), a fresh model at the saved weights
and a fresh optimizer, load_state_dict(), m more steps, against k + m steps without the break, bit for bit. Also:
whether each package's S scales its base step (the weights backed up before the base steps), and its erfi against
scipy's. A package that does not import is reported as not installed and left out.

A clip is a step after which S <= 0 (the weights sit at theta_ref).
"""

import argparse
import copy
import importlib.metadata
import io
import json
import math
import os
import statistics
import sys

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from scipy.special import erfi

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import ppo_control_lifelong as script  # noqa: E402
from trac import TRAC  # noqa: E402

BETAS = (0.9, 0.99, 0.999, 0.9999, 0.99999, 0.999999)
EPS = 1e-8
OURS, AUTHORS, PYTORCH_OPTIMIZER = "ours", "trac-optimizer", "pytorch-optimizer"
QUADRATIC_REACH = 0.1


def version(package, module):
    """The installed version, None where the module does not import."""
    try:
        importlib.import_module(module)
    except ImportError:
        return None
    return importlib.metadata.version(package)


def build_ours(params, lr):
    return TRAC(torch.optim.Adam(params, lr=lr, eps=EPS), betas=BETAS, eps=EPS)


def build_authors(params, lr):
    # As the control script's --optimizer trac-official builds it (a subclass of the Adam class), around the default Adam.
    return script.official_trac(torch.optim.Adam, BETAS, EPS)(params, lr=lr, eps=EPS)


def build_pytorch_optimizer(params, lr):
    from pytorch_optimizer import TRAC as PytorchOptimizerTRAC

    return PytorchOptimizerTRAC(torch.optim.Adam(params, lr=lr, eps=EPS), betas=BETAS, s_prev=EPS, eps=EPS)


def scale_of(name, optimizer):
    """S before the clip; 0 before the packages' first step (they make their state then)."""
    if isinstance(optimizer, TRAC):  # ours, and the variants
        return optimizer.scale
    key = "_trac" if name == AUTHORS else "trac"
    return float(optimizer.state[key]["s"].sum()) if key in optimizer.state else 0.0


def build_variant(departures):
    """Our TRAC with some of the authors' departures switched on, as ppo_control_lifelong.py's --trac-recover-base,
    --trac-sigma-init and --trac-float32-erfi build it (its TRACWithPackageDepartures; plain TRAC with none)."""
    args = script.Args(optimizer="trac", trac_betas=",".join(map(str, BETAS)), trac_eps=EPS, **departures)
    return lambda params, lr: script.our_trac(torch.optim.Adam(params, lr=lr, eps=EPS), args)


# The departures each variant switches on (the control script's flags); "paper" has none: plain TRAC, ours again.
VARIANTS = {
    "paper": {},
    "sigma0": {"trac_sigma_init": 1e-8},
    "recover": {"trac_recover_base": True},  # the script refuses it alone (S stays 0), the class runs it
    "erfi": {"trac_float32_erfi": True},
    "sigma0+recover": {"trac_sigma_init": 1e-8, "trac_recover_base": True},
    "all three": {"trac_sigma_init": 1e-8, "trac_recover_base": True, "trac_float32_erfi": True},
}


def small_mlp(seed):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(8, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1))


def synthetic_sequence(steps, shift_every, seed):
    """(the initial model, the minibatches, their loss): sin(x . w) regression, w redrawn every shift_every steps."""
    generator = torch.Generator().manual_seed(seed)
    inputs = torch.randn(1024, 8, generator=generator)
    batches = []
    for t in range(steps):
        if t % shift_every == 0:  # the task shift
            w = torch.randn(8, generator=generator)
        rows = torch.randint(0, len(inputs), (32,), generator=generator)
        batches.append((inputs[rows], torch.sin(inputs[rows] @ w)[:, None]))

    def loss(model, batch):
        x, y = batch
        return ((model(x) - y) ** 2).mean()

    return small_mlp(seed), batches, loss


def quadratic_sequence(steps, shift_every, seed, reach=QUADRATIC_REACH):
    """(the initial model, the minima, the loss): the same MLP's weights pulled to a minimum that jumps between
    theta_ref + reach z and theta_ref - reach z every shift_every steps (z ~ N(0, 1) per weight), so that each
    shift points the base iterate's displacement uphill: the sequence that drives S to 0."""
    model = small_mlp(seed)
    z = torch.randn(sum(p.numel() for p in model.parameters()), generator=torch.Generator().manual_seed(seed))
    minima = (flat(model) + reach * z, flat(model) - reach * z)

    def loss(model, minimum):
        return 0.5 * ((torch.cat([p.reshape(-1) for p in model.parameters()]) - minimum) ** 2).sum()

    return model, [minima[(t // shift_every) % 2] for t in range(steps)], loss


def ppo_loss(agent, batch, args):
    """ppo_control_lifelong.py's minibatch loss at its default flags (no value clip, no L2-init)."""
    obs, actions, old_logprobs, advantages, returns = batch
    log_probs = torch.log_softmax(agent.policy(obs), dim=-1)
    ratio = (log_probs.gather(1, actions[:, None])[:, 0] - old_logprobs).exp()
    clipped = torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
    pg_loss = torch.max(-advantages * ratio, -advantages * clipped).mean()
    entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
    v_loss = ((agent.value(obs).squeeze(-1) - returns) ** 2).mean()
    return pg_loss - args.ent_coef * entropy + args.vf_coef * v_loss


def real_sequence(steps, updates_per_task, env_id, lr, seed):
    """(the initial agent, the minibatches, their loss, the trained agent, the updates played) of a control-script run
    driven by our TRAC, cut at `steps` optimizer steps: rollouts as the script's episode mode plays them, each
    update's advantages and value targets by the script's functions, its epochs of shuffled minibatches."""
    args = script.Args(env_id=env_id, seed=seed, learning_rate=lr, num_tasks=1000, updates_per_task=updates_per_task)
    torch.manual_seed(seed)
    envs = [gym.make(env_id, max_episode_steps=args.max_episode_steps) for _ in range(args.num_envs)]
    obs_dim, num_actions = envs[0].observation_space.shape[0], envs[0].action_space.n
    obs_offsets, _ = script.draw_task_shifts(args, obs_dim)
    agent = script.Agent(obs_dim, num_actions, args)
    initial = copy.deepcopy(agent)
    optimizer = build_ours(agent.parameters(), lr)
    batches, update = [], 0
    while len(batches) < steps:
        update += 1
        task = (update - 1) // updates_per_task
        rows = []  # (obs, action, logprob, reward, next_obs, terminated) per env, one episode each
        with torch.inference_mode():
            for i, env in enumerate(envs):
                raw, _ = env.reset(seed=int(np.random.SeedSequence([seed, update, i]).generate_state(1)[0]))
                episode, done = [], False
                while not done:
                    obs = torch.as_tensor(raw + obs_offsets[task], dtype=torch.float32)
                    logprobs = torch.log_softmax(agent.policy(obs[None]), dim=-1)[0]
                    action = int(torch.multinomial(logprobs.exp(), 1))
                    raw, reward, terminated, truncated, _ = env.step(action)
                    next_obs = torch.as_tensor(raw + obs_offsets[task], dtype=torch.float32)
                    episode.append((obs, action, float(logprobs[action]), reward, next_obs, float(terminated)))
                    done = terminated or truncated
                rows.append(episode)
        b_obs, b_actions, b_logprobs, b_advantages, b_returns = [], [], [], [], []
        with torch.no_grad():
            for episode in rows:  # one env's episode as a (time, 1) rollout, cut at its end
                obs, actions, logprobs, rewards, next_obs, terminated = zip(*episode)
                obs, next_obs = torch.stack(obs), torch.stack(next_obs)
                rewards = torch.tensor(rewards, dtype=torch.float32)[:, None] * args.reward_scale
                terminated = torch.tensor(terminated)[:, None]
                dones = torch.zeros_like(terminated)
                dones[-1] = 1.0
                values, next_values = agent.value(obs), agent.value(next_obs)
                advantages = script.compute_gae(rewards, values, next_values, terminated, dones, args.gamma, args.gae_lambda)
                returns = script.discounted_reward_to_go(rewards, next_values, terminated, dones, args.gamma)
                b_obs.append(obs)
                b_actions.append(torch.tensor(actions))
                b_logprobs.append(torch.tensor(logprobs, dtype=torch.float32))
                b_advantages.append(advantages[:, 0])
                b_returns.append(returns[:, 0])
        b_obs, b_actions, b_logprobs = torch.cat(b_obs), torch.cat(b_actions), torch.cat(b_logprobs)
        b_advantages, b_returns = torch.cat(b_advantages), torch.cat(b_returns)
        b_advantages = (b_advantages - b_advantages.mean()) / (b_advantages.std(correction=0) + 1e-5)
        for _ in range(args.update_epochs):
            permutation = torch.randperm(len(b_obs))
            for start in range(0, len(b_obs), args.minibatch_size):
                if len(batches) == steps:
                    break
                mb = permutation[start : start + args.minibatch_size]
                batch = (b_obs[mb], b_actions[mb], b_logprobs[mb], b_advantages[mb], b_returns[mb])
                batches.append(batch)
                for p in agent.parameters():
                    p.grad = None
                ppo_loss(agent, batch, args).backward()
                optimizer.step()
    for env in envs:
        env.close()
    return initial, batches, lambda model, batch: ppo_loss(model, batch, args), agent, update


def flat(model):
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def distance(a, b):
    return float((a.double() - b.double()).norm())


def relative(a, b):
    """|a - b| / max(|a|, |b|): 0 where both are 0, at most 2."""
    top = max(abs(a), abs(b))
    return abs(a - b) / top if top > 0 else 0.0


class Runner:
    """One optimizer over its own copy of the initial model; after an exception it stops, its S None from then on."""

    def __init__(self, name, build, model0, lr):
        self.name, self.model = name, copy.deepcopy(model0)
        self.params = list(self.model.parameters())
        self.optimizer = build(self.params, lr)
        self.error = None

    def feed(self, grads):
        """One step on the given gradients (a flat vector, laid out as flat() lays out the weights)."""
        for p, g in zip(self.params, torch.split(grads, [p.numel() for p in self.params])):
            p.grad = g.view_as(p).clone()
        self.optimizer.step()

    def step(self, t, grads=None, batch=None, loss=None):
        """Open loop with `grads`, else closed loop on `batch`; returns the gradient taken (closed loop)."""
        if self.error is not None:
            return None
        try:
            if grads is None:
                for p in self.params:
                    p.grad = None
                loss(self.model, batch).backward()
                grads = torch.cat([p.grad.reshape(-1) for p in self.params])
            self.feed(grads)
        except Exception as error:  # the authors' package raises on a NaN S, its autograd switched off
            self.error = {"step": t, "error": f"{type(error).__name__}: {error}"[:200]}
            torch.set_grad_enabled(True)
        return grads

    def scale(self):
        return None if self.error is not None else scale_of(self.name, self.optimizer)


def run_lockstep(builders, model0, lr, batches=None, loss=None, bank=None, variants=()):
    """Every implementation one step at a time, closed loop on `batches` or open loop on `bank`, with S and the
    weights' distances after each step; the closed loop records our gradients."""
    runners = {name: Runner(name, build, model0, lr) for name, build in builders.items()}
    for name in variants:
        runners[name] = Runner(name, build_variant(VARIANTS[name]), model0, lr)
    mains = list(builders)
    pairs = [(a, b) for i, a in enumerate(mains) for b in mains[i + 1 :]] + [(v, m) for v in variants for m in mains]
    steps = len(batches) if bank is None else len(bank)
    scales = {name: [] for name in runners}
    distances = {f"{a}|{b}": [] for a, b in pairs}
    recorded = torch.empty(steps, sum(p.numel() for p in model0.parameters())) if bank is None else None
    from_reference, reference = [], flat(model0)
    for t in range(steps):
        for name, runner in runners.items():
            if bank is None:
                grads = runner.step(t + 1, batch=batches[t], loss=loss)
            else:
                grads = runner.step(t + 1, grads=bank[t])
            if name == OURS and recorded is not None:
                recorded[t] = grads
        weights = {name: flat(runner.model) for name, runner in runners.items()}
        for name, runner in runners.items():
            scales[name].append(runner.scale())
        for a, b in pairs:
            dead = runners[a].error or runners[b].error
            distances[f"{a}|{b}"].append(None if dead else distance(weights[a], weights[b]))
        from_reference.append(distance(weights[OURS], reference))
    result = {
        "scale": scales,
        "distance": distances,
        "ours_from_reference": from_reference,
        "clips": {name: clips(scales[name]) for name in runners},
        "errors": {name: runner.error for name, runner in runners.items()},
        "final_weights": {name: flat(runner.model) for name, runner in runners.items()},
    }
    return result, recorded


def clips(scales):
    """Steps after which S <= 0, numbered from 1 (ours' S_1 is 0 by construction: h_1 = 0): the count, the first
    after step 1 and the last, over the steps where S exists."""
    clipped = [t + 1 for t, s in enumerate(scales) if s is not None and s <= 0]
    later = [t for t in clipped if t > 1]
    return {
        "count": len(clipped),
        "first_after_step_1": later[0] if later else None,
        "last": later[-1] if later else None,
        "steps": clipped,
    }


def scale_gaps(a, b):
    """The relative gaps of two S series over steps 2 on (at step 1 ours is 0 and the packages' about 1e-7, from
    sigma's start: a gap of 1 that says nothing more); (median, max), or Nones where either series stopped."""
    gaps = [relative(x, y) for x, y in zip(a[1:], b[1:]) if x is not None and y is not None]
    return (statistics.median(gaps), max(gaps)) if gaps else (None, None)


def base_step_scale(name, build, lr, seed):
    """|theta_1 - theta_ref| / (S_1 |u_1|) after one step, u_1 bare Adam's first update on the same gradient, on a
    linear layer whose weights start at 0 (so that float32 keeps S_1 u_1 whole). 1 where S scales the base step (the
    weights are backed up before the base steps); about 1/eps (1e8) where the base stepped the weights first."""
    model = nn.Linear(16, 16)
    nn.init.zeros_(model.weight)
    nn.init.zeros_(model.bias)
    grads = torch.randn(sum(p.numel() for p in model.parameters()), generator=torch.Generator().manual_seed(seed))
    runner, adam = Runner(name, build, model, lr), Runner("adam", lambda p, lr: torch.optim.Adam(p, lr=lr, eps=EPS), model, lr)
    runner.feed(grads)
    adam.feed(grads)
    s1 = scale_of(name, runner.optimizer)
    return {"scale_1": s1, "ratio": flat(runner.model).norm().item() / (s1 * flat(adam.model).norm().item())}


ERFI_POINTS = (0.01, 0.5, 1 / math.sqrt(2), 1.0, 2.0, 4.0, 6.0, 9.0)


def erfi_errors(mains):
    """Each package's float32 erfi against scipy's float64, relative, at ERFI_POINTS (ours is scipy's)."""
    x = torch.tensor(ERFI_POINTS, dtype=torch.float32)
    exact = erfi(x.double().numpy())
    computed = {}
    if AUTHORS in mains:
        from trac_optimizer.trac import erfi as package_erfi

        computed[AUTHORS] = package_erfi(x)
    if PYTORCH_OPTIMIZER in mains:
        computed[PYTORCH_OPTIMIZER] = build_pytorch_optimizer([torch.zeros(1, requires_grad=True)], 0.01).erf_imag(x)
    return {name: (values.double().numpy() / exact - 1).tolist() for name, values in computed.items()}


def save_and_load(state):
    """A checkpoint's path: torch.save, then torch.load(weights_only=True)."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def describe(error):
    if isinstance(error, KeyError) and error.args and isinstance(error.args[0], torch.Tensor):
        return "KeyError: a Parameter of the model the state was saved from (its state is keyed by Parameter objects)"
    return f"{type(error).__name__}: {error}"[:200]


def round_trip(name, build, model0, lr, bank, k, m, via_scripts=False):
    """k steps, save, a fresh model and optimizer loaded from it, m steps, against k + m steps without the break."""
    straight = Runner(name, build, model0, lr)
    for t in range(k + m):
        straight.feed(bank[t])
    first = Runner(name, build, model0, lr)
    for t in range(k):
        first.feed(bank[t])
    saved_model = save_and_load(first.model.state_dict())
    saved = save_and_load(script.optimizer_state(first.optimizer) if via_scripts else first.optimizer.state_dict())
    model = copy.deepcopy(model0)
    model.load_state_dict(saved_model)
    outcome = {"implementation": name, "via": "the scripts' optimizer_state" if via_scripts else "state_dict()"}
    outcome.update(k=k, m=m, loaded=False, error=None, exact=False)
    try:
        resumed = Runner(name, build, model, lr)
        (script.load_optimizer_state if via_scripts else type(resumed.optimizer).load_state_dict)(resumed.optimizer, saved)
        outcome["loaded"] = True
        for t in range(k, k + m):
            resumed.feed(bank[t])
    except Exception as error:
        outcome["error"] = describe(error)
    else:
        gaps = [
            float((p.detach().double() - q.detach().double()).abs().max()) for p, q in zip(resumed.params, straight.params)
        ]
        same_scale = scale_of(name, resumed.optimizer) == scale_of(name, straight.optimizer)
        outcome.update(
            exact=max(gaps) == 0.0 and same_scale,
            max_weight_gap=max(gaps),
            scale_gap=abs(scale_of(name, resumed.optimizer) - scale_of(name, straight.optimizer)),
        )
    outcome["grad_enabled_after"] = torch.is_grad_enabled()
    torch.set_grad_enabled(True)
    return outcome


def fmt(x, spec=".4g"):
    return "-" if x is None else format(x, spec)


def print_steps(title, result, mains, every):
    """The table of one run: every `every` steps, step 1, and each step where an implementation's clip state changes."""
    scales, distances = result["scale"], result["distance"]
    steps = len(scales[OURS])
    clipped = {name: {t for t in result["clips"][name]["steps"]} for name in mains}
    changes = [t for t in range(2, steps + 1) if any((t in clipped[n]) != (t - 1 in clipped[n]) for n in mains)]
    shown = sorted({1, steps, *range(every, steps + 1, every), *changes[:12]})
    others = [n for n in mains if n != OURS]
    pairs = [key for key in distances if all(part in mains for part in key.split("|"))]
    print(f"\n### {title}\n")
    header = ["step"] + [f"S {n}" for n in mains] + [f"rel. S {n} vs ours" for n in others]
    header += [f"‖{key.replace('|', ' − ')}‖" for key in pairs] + ["‖ours − θ_ref‖", "S ≤ 0"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for t in shown:
        s = {n: scales[n][t - 1] for n in mains}
        rel = [None if s[n] is None else relative(s[n], s[OURS]) for n in others]
        cells = [str(t)] + [fmt(s[n]) for n in mains] + [fmt(r, ".2e") for r in rel]
        cells += [fmt(distances[key][t - 1], ".3g") for key in pairs] + [fmt(result["ours_from_reference"][t - 1], ".3g")]
        cells.append(", ".join(n for n in mains if t in clipped[n]) or "-")
        print("| " + " | ".join(cells) + " |")
    if len(changes) > 12:
        print(f"\n({len(changes) - 12} more steps where a clip state changes, in the JSON)")


def summarize(result, mains):
    """Per implementation: its clips, its error, its S against ours (median and largest relative gap), its final S."""
    rows = {}
    for name in mains:
        median, largest = scale_gaps(result["scale"][name], result["scale"][OURS])
        rows[name] = {**{k: v for k, v in result["clips"][name].items() if k != "steps"}, "error": result["errors"][name]}
        rows[name].update(
            median_rel_scale_vs_ours=median, max_rel_scale_vs_ours=largest, final_scale=result["scale"][name][-1]
        )
    return rows


def variants_table(result, mains, variants):
    """Each variant's S (median and largest relative gap) and final weights against each implementation's."""
    rows = {}
    for variant in variants:
        rows[variant] = {}
        for main in mains:
            median, largest = scale_gaps(result["scale"][variant], result["scale"][main])
            final = result["distance"][f"{variant}|{main}"][-1]
            rows[variant][main] = {"median_rel_scale": median, "max_rel_scale": largest, "final_distance": final}
    return rows


def print_variants(title, rows, mains):
    print(f"\n### {title}: ours with the authors' departures switched on, the control script's flags (open loop)\n")
    header = ["variant"] + [f"rel. S vs {m}: median / max" for m in mains] + [f"final ‖w − {m}‖" for m in mains]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for variant, row in rows.items():
        cells = [variant] + [
            f"{fmt(row[m]['median_rel_scale'], '.2e')} / {fmt(row[m]['max_rel_scale'], '.2e')}" for m in mains
        ]
        cells += [fmt(row[m]["final_distance"], ".3g") for m in mains]
        print("| " + " | ".join(cells) + " |")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--synthetic-steps", type=int, default=1000)
    parser.add_argument("--shift-every", type=int, default=200, help="synthetic: steps per task")
    parser.add_argument("--real-steps", type=int, default=500, help="real: optimizer steps (minibatches) recorded")
    parser.add_argument("--updates-per-task", type=int, default=5, help="real: PPO updates per task")
    parser.add_argument("--env-id", default="CartPole-v1", choices=script.ENV_IDS)
    parser.add_argument("--lr", type=float, default=0.01, help="Adam's lr in every implementation (the script's default)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--every", type=int, default=100, help="a table row every this many steps (and at clip changes)")
    parser.add_argument("--round-trip", default="100,100", help="k,m: steps before and after the save")
    parser.add_argument("--json", help="write every number here")
    args = parser.parse_args()
    k, m = (int(x) for x in args.round_trip.split(","))
    for flag, value in (("--synthetic-steps", args.synthetic_steps), ("--real-steps", args.real_steps)):
        if value < k + m:
            parser.error(f"{flag} must be at least k + m = {k + m} (--round-trip)")
    if min(args.shift_every, args.updates_per_task, args.every, k, m) < 1:
        parser.error("--shift-every, --updates-per-task, --every and --round-trip's k and m must be at least 1")
    torch.set_num_threads(1)

    versions = {"torch": torch.__version__, AUTHORS: version(AUTHORS, "trac_optimizer")}
    versions[PYTORCH_OPTIMIZER] = version(PYTORCH_OPTIMIZER, "pytorch_optimizer")
    builders = {OURS: build_ours, AUTHORS: build_authors, PYTORCH_OPTIMIZER: build_pytorch_optimizer}
    for package in (AUTHORS, PYTORCH_OPTIMIZER):
        if versions[package] is None:
            print(f"note: {package} not installed (pip install -r benchmarks/requirements.txt): left out", file=sys.stderr)
            del builders[package]
    mains = list(builders)
    variants = list(VARIANTS) if AUTHORS in builders else [v for v, o in VARIANTS.items() if "trac_float32_erfi" not in o]
    print("versions: " + ", ".join(f"{n} {v or 'not installed'}" for n, v in versions.items()))

    out = {"versions": versions, "settings": vars(args), "sequences": {}, "round_trip": [], "base_step_order": {}}
    model, batches, loss = synthetic_sequence(args.synthetic_steps, args.shift_every, args.seed)
    sequences = {"synthetic": (model, batches, loss, {})}
    model, batches, loss = quadratic_sequence(args.synthetic_steps, args.shift_every, args.seed)
    sequences["quadratic"] = (model, batches, loss, {})
    initial, batches, loss, driver, updates = real_sequence(
        args.real_steps, args.updates_per_task, args.env_id, args.lr, args.seed
    )
    sequences["real"] = (initial, batches, loss, {"driver": driver, "updates": updates})
    for name, (model0, batches, loss, extra) in sequences.items():
        closed, bank = run_lockstep(builders, model0, args.lr, batches=batches, loss=loss)
        opened, _ = run_lockstep(builders, model0, args.lr, bank=bank, variants=variants)
        checks = {"ours_open_equals_closed": bool(torch.equal(opened["final_weights"][OURS], closed["final_weights"][OURS]))}
        if "driver" in extra:  # the closed loop replays the recording run's losses: ours must land where it did
            checks["ours_closed_equals_recording_run"] = bool(
                torch.equal(closed["final_weights"][OURS], flat(extra["driver"]))
            )
            checks["ppo_updates"] = extra["updates"]
        label = f"{name} ({args.env_id}, {extra['updates']} PPO updates)" if "driver" in extra else name
        for loop, result in (("open loop", opened), ("closed loop", closed)):
            print_steps(f"{label}, {loop}", result, mains, args.every)
        print_variants(label, variants_table(opened, mains, variants), mains)
        out["sequences"][name] = {"checks": checks, "steps": len(batches)}
        for loop, result in (("open_loop", opened), ("closed_loop", closed)):
            result.pop("final_weights")
            out["sequences"][name][loop] = {**result, "summary": summarize(result, mains)}
        out["sequences"][name]["variants"] = variants_table(opened, mains, variants)
        print(f"\nchecks: {checks}")
        for impl in mains:
            out["round_trip"].append({"sequence": name, **round_trip(impl, builders[impl], model0, args.lr, bank, k, m)})
            if impl == AUTHORS:
                trip = round_trip(impl, builders[impl], model0, args.lr, bank, k, m, via_scripts=True)
                out["round_trip"].append({"sequence": name, **trip})

    print("\n### Clips (S <= 0 after the step) and S against ours (relative gaps over steps 2 on)\n")
    header = (
        "| sequence | loop | implementation | steps with S ≤ 0 | first after step 1 | last | rel. S vs ours: median / max |"
    )
    print(header + " final S | error |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, data in out["sequences"].items():
        for loop in ("open_loop", "closed_loop"):
            for impl in mains:
                row = data[loop]["summary"][impl]
                rel = f"{fmt(row['median_rel_scale_vs_ours'], '.2e')} / {fmt(row['max_rel_scale_vs_ours'], '.2e')}"
                error = row["error"] and f"step {row['error']['step']}: {row['error']['error']}"
                cells = [name, loop.replace("_", " "), impl, str(row["count"]), fmt(row["first_after_step_1"], "d")]
                cells += [fmt(row["last"], "d"), rel, fmt(row["final_scale"]), error or "-"]
                print("| " + " | ".join(cells) + " |")

    for impl in mains[1:]:
        out["base_step_order"][impl] = base_step_scale(impl, builders[impl], args.lr, args.seed)
    print("\n### The base step's scale after step 1: |θ_1 − θ_ref| / (S_1 |u_1|) (1: S scales it; ~1e8: it is not)\n")
    for impl, row in out["base_step_order"].items():
        print(f"- {impl}: S_1 = {fmt(row['scale_1'])}, ratio {fmt(row['ratio'], '.6g')}")

    out["erfi_relative_error"] = {"x": list(ERFI_POINTS), **erfi_errors(mains)}
    print("\n### erfi against scipy's float64 (relative error; the argument rounded to float32 first)\n")
    print("| x | " + " | ".join(f"{x:.4g}" for x in ERFI_POINTS) + " |")
    print("|" + "---|" * (len(ERFI_POINTS) + 1))
    for name, errors in out["erfi_relative_error"].items():
        if name != "x":
            print(f"| {name} | " + " | ".join(f"{e:+.2e}" for e in errors) + " |")

    print(f"\n### State-dict round trip: {k} steps, save, fresh model and optimizer, load, {m} steps (open-loop gradients)\n")
    print(
        "| sequence | implementation | saved with | loaded | continues bit for bit | max weight gap | error | autograd after |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for row in out["round_trip"]:
        print(
            f"| {row['sequence']} | {row['implementation']} | {row['via']} | {row['loaded']} | {row['exact']} | "
            f"{fmt(row.get('max_weight_gap'), '.3g')} | {row['error'] or '-'} | {row['grad_enabled_after']} |"
        )

    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
