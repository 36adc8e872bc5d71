"""A seed gives Adam, TRAC and Mechanic the same start, so aggregate.py may pair their runs by seed.

aggregate.py's p-values and intervals pair two methods' runs at the same seed (experiments/aggregate.py,
MIN_COMMON_SEEDS). That is right only if seed k gives every optimizer the same initial weights, the
same shift schedule and the same episodes. These tests run ppo_control_lifelong.py itself, unedited, as
a subprocess (3 tasks of 1 update, episodes cut at 20 steps) for --optimizer adam, trac and mechanic at
one seed, plus adam at another seed so that "the same" is not vacuous, and compare what the runs wrote.
"""

import pytest
import torch

from run_files import TINY, finish, read_metrics, start

SCRIPT = "ppo_control_lifelong.py"
FLAGS = [*TINY[SCRIPT], *"--num-tasks 3 --updates-per-task 1 --max-episode-steps 20 --checkpoint-every 1".split()]
SEED, OTHER_SEED = 3, 4
RUNS = {"adam": SEED, "trac": SEED, "mechanic": SEED, "adam-other-seed": OTHER_SEED}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{name: (metrics rows, checkpoint)} of the four tiny runs, made at once."""
    root = tmp_path_factory.mktemp("paired")
    processes = {
        name: start(SCRIPT, *FLAGS, "--optimizer", name.split("-")[0], "--seed", seed, "--run-dir", root / name)
        for name, seed in RUNS.items()
    }
    out = {}
    for name, process in processes.items():
        rc, stdout, stderr = finish(process)
        assert rc == 0, stdout[-2000:] + stderr[-2000:]
        checkpoint = torch.load(root / name / "checkpoint.pt", map_location="cpu", weights_only=True)
        out[name] = read_metrics(root / name), checkpoint
    return out


def flat(tensors):
    return torch.cat([t.detach().reshape(-1) for t in tensors])


def test_a_seed_gives_every_optimizer_the_same_shift_schedule(runs):
    """The obs_offset of each task, as each run logged it at the task's first update."""
    offsets = {name: [row["obs_offset"] for row in rows if "obs_offset" in row] for name, (rows, _) in runs.items()}
    assert len(offsets["adam"]) == 3 and offsets["adam"][0] == [0.0] * 4  # task 1 is unshifted
    assert all(any(value != 0 for value in task) for task in offsets["adam"][1:])
    assert offsets["trac"] == offsets["adam"] == offsets["mechanic"]
    assert offsets["adam-other-seed"][1:] != offsets["adam"][1:]


def test_a_seed_gives_every_optimizer_the_same_initial_weights(runs):
    """The script keeps a copy of the weights as built, before any update (l2_init_reference, the point
    that --l2-init-coef pulls towards), and saves it in every checkpoint whatever the optimizer. Those
    copies must be equal, bit for bit, for adam, trac and mechanic at one seed, and differ at another
    seed. Two checks keep this from proving less than it seems: the copy is the start, not the weights
    at the checkpoint (Adam's weights after its 3 updates differ from it), and it is the point TRAC
    itself started from (TRAC's own saved reference point, the weights when TRAC was built, equals it),
    so it is not a copy made apart from the network the run trained."""
    start = {name: flat(checkpoint["l2_init_reference"]) for name, (_, checkpoint) in runs.items()}
    assert torch.equal(start["adam"], start["trac"]) and torch.equal(start["adam"], start["mechanic"])
    assert not torch.equal(start["adam"], start["adam-other-seed"])

    _, adam = runs["adam"]
    trained = flat(adam["agent"][name] for name in adam["agent"])
    assert trained.shape == start["adam"].shape and not torch.equal(trained, start["adam"])
    _, trac = runs["trac"]
    assert torch.equal(flat(trac["optimizer"]["reference"]), start["trac"])


def test_a_seed_gives_every_optimizer_the_same_first_rollout(runs):
    """Update 1's rollout comes before any optimizer step: the same initial policy, the same sampling
    generator and the same episode seeds must give the same episodes, whatever the optimizer."""
    first = {name: rows[0] for name, (rows, _) in runs.items()}
    fields = ("episode_return", "episodes", "global_step")
    assert first["adam"]["episodes"] >= 1
    for name in ("trac", "mechanic"):
        assert [first[name][f] for f in fields] == [first["adam"][f] for f in fields], name
