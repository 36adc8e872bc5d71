"""The plasticity diagnostics (dormant units, feature rank, weight norm, distance from the initial weights, gradient norm):
the one function, the same in the four scripts, on hand-made networks whose answers are known; then the fields of tiny
runs of each script, in metrics.jsonl and W&B, and through a resume."""

import ast
import json
import math
import os
import signal
import sys
import time

import pytest
import torch
import torch.nn as nn

from run_files import ENV, REPO, TINY, finish, read_metrics, run, start, untimed

sys.path.insert(0, str(REPO))
import ppo_control_lifelong as control  # noqa: E402  (its run lives under __main__, importing is free)
import ppo_minatar_lifelong as minatar  # noqa: E402

SCRIPTS = ("ppo_control_lifelong.py", "ppo_procgen_lifelong.py", "ppo_atari_lifelong.py", "ppo_minatar_lifelong.py")
MINATAR_TINY = (
    "--games Breakout,SpaceInvaders --num-tasks 2 --num-envs 2 --num-steps 16 --num-minibatches 2 --steps-per-task 96 "
    "--no-cuda"
).split()
VISION_FIELDS = ("dormant_fraction", "feature_rank", "weight_norm", "distance_from_init", "grad_norm")
CONTROL_FIELDS = ("dormant_fraction_policy", "dormant_fraction_value", "feature_rank_policy", "feature_rank_value")
CONTROL_FIELDS += ("weight_norm", "distance_from_init", "grad_norm")
SHARED_CONSTANTS = ("DORMANT_TAU", "RANK_DELTA", "DIAGNOSTIC_ROWS")
diagnostics = control.plasticity_diagnostics


def test_the_function_and_its_constants_are_the_same_in_every_script():
    found = []
    for script in SCRIPTS:
        with open(os.path.join(REPO, script)) as f:
            source = f.read()
        tree = ast.parse(source)
        function = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "plasticity_diagnostics")
        assigned = {n.targets[0].id: n.value for n in tree.body if isinstance(n, ast.Assign) and hasattr(n.targets[0], "id")}
        constants = {name: ast.literal_eval(assigned[name]) for name in SHARED_CONSTANTS}
        assert "HIDDEN_ACTIVATIONS" in assigned, script  # each script names its own networks' activations
        found.append((ast.get_source_segment(source, function), constants))
    assert all(item == found[0] for item in found)
    assert found[0][1] == {"DORMANT_TAU": 0.025, "RANK_DELTA": 0.01, "DIAGNOSTIC_ROWS": 256}


def linear(weight, bias=None):
    weight = torch.tensor(weight, dtype=torch.float32)
    layer = nn.Linear(weight.shape[1], weight.shape[0])
    with torch.no_grad():
        layer.weight.copy_(weight)
        layer.bias.copy_(torch.zeros(weight.shape[0]) if bias is None else torch.tensor(bias, dtype=torch.float32))
    return layer


def test_dormant_units_and_rank_of_a_hand_made_network():
    # Layer 1: units 0 and 1 pass x0 and x1 (mean |h| 0.75 each), unit 2 is dead (0), unit 3 is 0.01 x0 (0.0075): the
    # layer's mean is 0.376875, tau times it 0.0094, so units 2 and 3 are dormant. Layer 2: h0 + h1, twice that, and
    # relu(-(h0 + h1)) = 0, dormant: 3 of 7 units in all; its features are rank 1 (two proportional columns, one zero).
    network = nn.Sequential(
        linear([[1, 0], [0, 1], [0, 0], [0.01, 0]], [0, 0, -1, 0]),
        nn.ReLU(),
        linear([[1, 1, 0, 0], [2, 2, 0, 0], [-1, -1, 0, 0]]),
        nn.ReLU(),
    )
    inputs = torch.tensor([[1.0, 0], [0, 1], [2, 0], [0, 2]])
    params = [torch.tensor([3.0, 0.0]), torch.tensor([4.0])]
    rng, weights = torch.get_rng_state(), [p.clone() for p in network.parameters()]
    got = diagnostics({"": network, "_twice": network}, inputs, params, [torch.zeros(2), torch.tensor([1.0])])
    assert got == {
        "dormant_fraction": 3 / 7,  # a count over a count, not rounded to float32
        "feature_rank": 1,
        "dormant_fraction_twice": 3 / 7,
        "feature_rank_twice": 1,
        "weight_norm": 5.0,  # sqrt(3^2 + 0^2 + 4^2), every tensor as one vector
        "distance_from_init": pytest.approx(math.sqrt(3**2 + 3**2)),
    }
    assert isinstance(got["feature_rank"], int)
    # No random number drawn, no weight moved, no hook left behind, no gradient made.
    assert torch.equal(torch.get_rng_state(), rng)
    assert all(torch.equal(p, w) and p.grad is None for p, w in zip(network.parameters(), weights))
    assert not any(module._forward_hooks or module._forward_pre_hooks for module in network.modules())
    assert diagnostics({"": network}, inputs, params, params)["distance_from_init"] == 0.0  # at the initial weights


@pytest.mark.parametrize(
    "singular, rank", [([1.0, 1.0, 1.0, 0.0], 3), ([100.0, 0.5, 0.5], 1), ([100.0, 1.5], 2), ([0.0, 0.0], 0)]
)
def test_feature_rank_is_srank_with_delta_001(singular, rank):
    # Diagonal features: their singular values are the diagonal. srank: the fewest that make 99% of the sum
    # (100 of 101 is past 99%, 100 of 101.5 is not); all-zero features have rank 0 and are all dormant.
    features = torch.diag(torch.tensor(singular))
    got = diagnostics({"": nn.Sequential(nn.ReLU())}, features, [torch.ones(1)], [torch.ones(1)])
    assert got["feature_rank"] == rank
    if rank == 0:
        assert got["dormant_fraction"] == 1.0


def test_activations_that_overflow_give_nan_not_an_error():
    # Weights on their way to diverging (finite, but 1e30 times 1e30 overflows float32): the SVD would raise on inf, so
    # dormant_fraction and feature_rank are NaN (null in a row); the weights' norms are still computed.
    network = nn.Sequential(linear([[1e30], [1.0]]), nn.ReLU(), linear([[1e30, 0], [0, 1]]), nn.ReLU())
    got = diagnostics({"": network}, torch.tensor([[1.0], [2.0]]), [torch.tensor([3.0, 4.0])], [torch.zeros(2)])
    assert math.isnan(got["dormant_fraction"]) and math.isnan(got["feature_rank"])
    assert (got["weight_norm"], got["distance_from_init"]) == (5.0, 5.0)


def test_a_conv_channel_is_one_unit_averaged_over_its_positions():
    # Two channels of a 1x1 conv: the first passes the input, the second is dead; then 3 units after a Linear, one
    # dead. The Flatten between them is not a unit layer.
    conv = nn.Conv2d(1, 2, kernel_size=1)
    with torch.no_grad():
        conv.weight.copy_(torch.tensor([1.0, 0.0]).view(2, 1, 1, 1))
        conv.bias.zero_()
    network = nn.Sequential(conv, nn.ReLU(), nn.Flatten(), linear([[1] * 8, [0] * 8, [2] * 8]), nn.ReLU())
    inputs = torch.arange(1.0, 9.0).view(2, 1, 2, 2)
    got = diagnostics({"": network}, inputs, [torch.ones(1)], [torch.ones(1)])
    assert got["dormant_fraction"] == 2 / 5 and got["feature_rank"] == 1


@pytest.mark.parametrize("activation, dormant", [("leaky_relu", 1 / 3), ("relu", 1 / 3), ("crelu", 2 / 3)])
def test_control_counts_every_hidden_unit_of_its_activations(activation, dormant):
    # The first Linear zeroed: its layer's 128 units are all 0, dormant. The next two give 1 to every pre-activation:
    # LeakyReLU and ReLU pass it (none dormant), CReLU's [relu(1), relu(-1)] makes half its 128 outputs 0. So 128 of
    # 384 units dormant, or 128 + 64 + 64; the last features are one row repeated: rank 1.
    mlp = control.make_mlp(4, 2, control.Args(activation=activation))
    linears = [layer for layer in mlp if isinstance(layer, nn.Linear)]
    with torch.no_grad():
        for i, layer in enumerate(linears[: control.NUM_HIDDEN_LAYERS]):
            layer.weight.zero_()
            layer.bias.fill_(0.0 if i == 0 else 1.0)
    got = diagnostics({"": mlp}, torch.ones(5, 4), list(mlp.parameters()), list(mlp.parameters()))
    assert got["dormant_fraction"] == dormant and got["feature_rank"] == 1


def check_rows(rows, names, width):
    for row in rows:
        for name in names:
            value = row[name]
            assert isinstance(value, (int, float)) and math.isfinite(value), (name, row)
            if name.startswith("dormant_fraction"):
                assert 0 <= value <= 1, (name, row)
            elif name.startswith("feature_rank"):
                assert isinstance(value, int) and 1 <= value <= width, (name, row)
            else:
                assert value >= 0, (name, row)
        assert row["weight_norm"] > 0 and row["grad_norm"] > 0 and row["diagnostics_time_s"] >= 0, row


RUNS = {  # name: (script, flags, the fields, the last hidden layer's width)
    "control": ("ppo_control_lifelong.py", TINY["ppo_control_lifelong.py"], CONTROL_FIELDS, 128),
    "control-frozen": (
        "ppo_control_lifelong.py",
        [*TINY["ppo_control_lifelong.py"], "--optimizer", "adam", "--learning-rate", "0"],
        CONTROL_FIELDS,
        128,
    ),
    "control-injection": (
        "ppo_control_lifelong.py",
        [*TINY["ppo_control_lifelong.py"], "--plasticity-injection", "--max-grad-norm", "0.001"],
        CONTROL_FIELDS,
        128,
    ),
    "procgen": ("ppo_procgen_lifelong.py", TINY["ppo_procgen_lifelong.py"], VISION_FIELDS, 256),
    "atari": ("ppo_atari_lifelong.py", TINY["ppo_atari_lifelong.py"], VISION_FIELDS, 256),
    "minatar": ("ppo_minatar_lifelong.py", MINATAR_TINY, VISION_FIELDS, 128),
    "minatar-frozen": (
        "ppo_minatar_lifelong.py",
        [*MINATAR_TINY, "--optimizer", "adam", "--learning-rate", "0"],
        VISION_FIELDS,
        128,
    ),
}


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """The run dir of each run of RUNS, run two at a time (the machine has two cores); each ends with a checkpoint."""
    root, names = tmp_path_factory.mktemp("diagnostics"), list(RUNS)
    for pair in (names[i : i + 2] for i in range(0, len(names), 2)):
        processes = {name: start(RUNS[name][0], *RUNS[name][1], "--run-dir", str(root / name)) for name in pair}
        for name, process in processes.items():
            rc, _, stderr = finish(process)
            assert rc == 0, (name, stderr[-3000:])
    return {name: root / name for name in RUNS}


@pytest.mark.parametrize("name", RUNS)
def test_every_row_has_the_diagnostics_in_range(tiny_runs, name):
    _, _, fields, width = RUNS[name]
    rows = read_metrics(tiny_runs[name])
    check_rows(rows, fields, width)
    if name.endswith("-frozen"):  # never trained: still at the initial weights, though the gradients are not 0
        assert all(row["distance_from_init"] == 0.0 for row in rows)
        assert len({row["weight_norm"] for row in rows}) == 1
    else:
        assert all(row["distance_from_init"] > 0 for row in rows)


def test_control_injection_measures_the_fresh_networks_from_their_own_start(tiny_runs):
    # At task 1's first update the fresh copies have had one update, the first networks three: the distance drops.
    rows = read_metrics(tiny_runs["control-injection"])
    assert rows[3]["task"] == 1 and rows[3]["distance_from_init"] < rows[2]["distance_from_init"]
    # The norm before clipping: clipped to 0.001, a minibatch's gradient would log at most that.
    assert all(row["grad_norm"] > 0.001 for row in rows)


def initial_weights_of(checkpoint):
    return checkpoint["l2_init_reference"] if "l2_init_reference" in checkpoint else checkpoint["initial_weights"]


def norm(tensors):  # in float64, apart from the scripts' float32 sums
    return math.sqrt(sum(float((t.double() ** 2).sum()) for t in tensors))


def test_a_checkpoint_holds_the_weights_that_the_last_row_measured(tiny_runs):
    # Every run ends with a checkpoint of the weights after its last update: the last row's weight_norm and
    # distance_from_init are theirs, and their distance from the initial weights the checkpoint keeps.
    for name in ("control", "procgen", "atari", "minatar"):
        checkpoint = torch.load(tiny_runs[name] / "checkpoint.pt", weights_only=True)
        weights, initial = list(checkpoint["agent"].values()), initial_weights_of(checkpoint)
        last = read_metrics(tiny_runs[name])[-1]
        assert last["weight_norm"] == pytest.approx(norm(weights), rel=1e-5), name
        distances = [w - w0 for w, w0 in zip(weights, initial, strict=True)]
        assert last["distance_from_init"] == pytest.approx(norm(distances), rel=1e-4), name
    # The weights a vision script keeps are those its agent was built with after the seed: what a resume from a
    # checkpoint saved before the diagnostics (which has none) falls back to.
    torch.manual_seed(1)
    fresh = minatar.Agent(minatar.input_channels("shared"), "minatar")
    kept = torch.load(tiny_runs["minatar"] / "checkpoint.pt", weights_only=True)["initial_weights"]
    assert all(torch.equal(w, p) for w, p in zip(kept, fresh.parameters(), strict=True))


RESUMED = {  # name: (the run of RUNS it interrupts and resumes, whether the checkpoint loses its initial weights)
    "control": ("control", False),
    "procgen": ("procgen", False),
    "atari": ("atari", False),
    "minatar": ("minatar", False),
    "minatar-old-checkpoint": ("minatar", True),
}


@pytest.fixture(scope="module")
def resumed_runs(tmp_path_factory):
    """Each run of RESUMED stopped by SIGTERM after its first row (a checkpoint then), then resumed to its end: its run
    dir and the update it stopped after."""
    root, names, stopped = tmp_path_factory.mktemp("resumed"), list(RESUMED), {}
    for pair in (names[i : i + 2] for i in range(0, len(names), 2)):
        processes = {}
        for name in pair:
            script, flags, _, _ = RUNS[RESUMED[name][0]]
            processes[name] = start(script, *flags, "--checkpoint-every", "0", "--run-dir", str(root / name))
        signalled, deadline = set(), time.time() + 300
        while len(signalled) < len(pair) and time.time() < deadline:
            for name, process in processes.items():
                path = root / name / "metrics.jsonl"
                if name not in signalled and path.exists() and path.read_text().count("\n") >= 1:
                    process.send_signal(signal.SIGTERM)
                    signalled.add(name)
            time.sleep(0.01)
        for name, process in processes.items():
            rc, _, stderr = finish(process)
            assert rc == 128 + signal.SIGTERM, (name, rc, stderr[-3000:])
            stopped[name] = len(read_metrics(root / name))
            if RESUMED[name][1]:  # as saved before the diagnostics
                checkpoint = torch.load(root / name / "checkpoint.pt", weights_only=True)
                del checkpoint["initial_weights"]
                torch.save(checkpoint, root / name / "checkpoint.pt")
        # --checkpoint-every (a flag a resume may change): the resumed session ends with a checkpoint of its own
        resumes = {name: start(RUNS[RESUMED[name][0]][0], "--resume", root / name, "--checkpoint-every", 100) for name in pair}
        for name, process in resumes.items():
            rc, _, stderr = finish(process)
            assert rc == 0, (name, stderr[-3000:])
    return {name: (root / name, stopped[name]) for name in RESUMED}


@pytest.mark.parametrize("name", RESUMED)
def test_a_resumed_run_measures_from_the_weights_the_run_started_with(tiny_runs, resumed_runs, name):
    reference_dir, (run_dir, stopped) = tiny_runs[RESUMED[name][0]], resumed_runs[name]
    rows, reference = read_metrics(run_dir), read_metrics(reference_dir)
    assert len(rows) == len(reference) == 6 and 1 <= stopped < 6
    assert rows[-1]["distance_from_init"] > 0
    final, reference_final = (torch.load(d / "checkpoint.pt", weights_only=True) for d in (run_dir, reference_dir))
    assert final["update"] == 6
    assert all(torch.equal(a, b) for a, b in zip(initial_weights_of(final), initial_weights_of(reference_final), strict=True))
    weights = list(final["agent"].values())
    distances = [w - w0 for w, w0 in zip(weights, initial_weights_of(final), strict=True)]
    assert rows[-1]["distance_from_init"] == pytest.approx(norm(distances), rel=1e-4)
    if name.startswith(("control", "minatar")):  # bit for bit, the diagnostics included
        assert untimed(rows) == untimed(reference)
    else:  # Procgen and Atari start fresh episodes after a resume: only the rows before it are the same
        assert untimed(rows[:stopped]) == untimed(reference[:stopped])


WANDB_STUB = """
import json, os

class Run:
    id = "stub"

    def log(self, row, step):
        with open(os.environ["WANDB_STUB_LOG"], "a") as f:
            f.write(json.dumps({"step": step, **row}) + "\\n")

    def finish(self, exit_code=0):
        pass

def init(**kwargs):
    return Run()
"""


def test_wandb_gets_the_diagnostics_of_every_row(tmp_path):
    # A stand-in `wandb` module records what the run logs: each row's diagnostics, as metrics.jsonl has them.
    (tmp_path / "stub").mkdir()
    (tmp_path / "stub" / "wandb.py").write_text(WANDB_STUB)
    log, env = (
        tmp_path / "wandb.jsonl",
        {**ENV, "PYTHONPATH": str(tmp_path / "stub"), "WANDB_STUB_LOG": str(tmp_path / "wandb.jsonl")},
    )
    run("ppo_minatar_lifelong.py", *MINATAR_TINY, "--track", "--run-dir", tmp_path / "run", env=env)
    logged, rows = [json.loads(line) for line in log.read_text().splitlines()], read_metrics(tmp_path / "run")
    assert len(logged) == len(rows) == 6
    for entry, row in zip(logged, rows):
        assert entry["step"] == row["global_step"]
        assert {name: entry[name] for name in (*VISION_FIELDS, "diagnostics_time_s")} == {
            name: row[name] for name in (*VISION_FIELDS, "diagnostics_time_s")
        }
