"""TRAC against an independent float64 implementation, closed forms, edge cases, and its interface."""

import copy
import math
import os
import pickle

import numpy as np
import pytest
import torch
from scipy.special import erfi

import trac
from trac import TRAC

BETAS = (0.9, 0.99, 0.999, 0.9999, 0.99999, 0.999999)
EPS = 1e-8
# benchmarks/gpu_check.py runs this file with TRAC_TEST_DEVICE=cuda: the tests that build their
# parameters with make_params, make_model or run_fixed_gradient then run on the GPU.
DEVICE = torch.device(os.environ.get("TRAC_TEST_DEVICE", "cpu"))


class NumpyTRACWithSGD:
    """TRAC as the paper states it, Algorithm 1 with Algorithm 2 as its tuners (Muppidi, Zhang, Yang,
    "Fast TRAC: A Parameter-Free Optimizer for Lifelong Reinforcement Learning", NeurIPS 2024), with
    SGD as Base, in numpy for a flat float64 parameter vector. It takes the two departures that
    trac.py's docstring lists for h_t and the clip at 0; the step numbers are trac.py's."""

    def __init__(self, theta0, lr, betas=BETAS, eps=EPS):
        self.lr = lr
        self.weight_decay = 0.0
        self.betas = np.array(betas)
        self.eps = eps
        self.ref = theta0.copy()
        self.base = theta0.copy()
        self.theta = theta0.copy()
        self.v = np.zeros(len(betas))
        self.sigma = np.zeros(len(betas))
        self.scale = 0.0

    def step(self, g):
        h = float(g @ (self.base - self.ref))  # step 2, Alg. 1's h_t
        self.base = self.base - self.lr * (g + self.weight_decay * self.base)  # step 1, Alg. 1's base update (SGD)
        self.v = self.betas**2 * self.v + h**2  # step 3, Alg. 2's update of v
        self.sigma = self.betas * self.sigma - h  # step 3, Alg. 2's update of sigma
        # step 3, Alg. 2's output
        s = (self.eps / erfi(1 / np.sqrt(2))) * erfi(self.sigma / (np.sqrt(2 * self.v) + self.eps))
        self.scale = float(s.sum())  # step 4, Alg. 1's sum
        self.theta = self.ref + max(self.scale, 0.0) * (self.base - self.ref)  # step 5, Alg. 1's new weights


def flat(params):
    return torch.cat([p.detach().reshape(-1) for p in params]).cpu().numpy()


def make_params(dtype=torch.float64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    shapes = [(3, 4), (5,), (2, 2, 2)]
    return [torch.nn.Parameter(torch.randn(s, generator=gen, dtype=dtype).to(DEVICE)) for s in shapes]


def set_grads(params, flat_grad):
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = torch.from_numpy(flat_grad[offset : offset + n].copy()).reshape(p.shape).to(p.device, p.dtype)
        offset += n


def test_matches_float64_reference_on_a_noisy_quadratic_loss():
    # The gradient is taken at theta_t (autograd here, by hand in numpy). Noise keeps it far from
    # zero: near the optimum both sides' gradients would be rounding noise and disagree in relative terms.
    params = make_params()
    n = sum(p.numel() for p in params)
    rng = np.random.default_rng(1)
    a = rng.normal(size=(n, n))
    hessian = a @ a.T / n + np.eye(n)
    target = rng.normal(size=n) * 3
    hessian_t = torch.from_numpy(hessian)
    target_t = torch.from_numpy(target)
    optimizer = TRAC(torch.optim.SGD(params, lr=0.05))
    reference = NumpyTRACWithSGD(flat(params), lr=0.05)
    scales = []
    for _ in range(400):
        noise = rng.normal(size=n)
        optimizer.zero_grad()
        theta = torch.cat([p.reshape(-1) for p in params])
        loss = 0.5 * (theta - target_t) @ hessian_t @ (theta - target_t) + theta @ torch.from_numpy(noise)
        loss.backward()
        optimizer.step()
        reference.step(hessian @ (reference.theta - target) + noise)
        np.testing.assert_allclose(flat(params), reference.theta, rtol=1e-9, atol=1e-12)
        assert optimizer.scale == pytest.approx(reference.scale, rel=1e-9, abs=1e-18)
        scales.append(optimizer.scale)
    # The run must exercise the interesting range, not sit at S ~ eps.
    assert max(scales) > 0.1


WEIGHT_DECAY_SCHEDULES = {
    "off": lambda t: 0.0,  # SGD steps the displacement theta_base - theta_ref in place
    "on": lambda t: 0.01,  # SGD steps a stored theta_base
    "on from step 200 to 400": lambda t: 0.01 if 200 <= t < 400 else 0.0,  # both, and the switches
}


@pytest.mark.parametrize("weight_decay", WEIGHT_DECAY_SCHEDULES.values(), ids=WEIGHT_DECAY_SCHEDULES.keys())
def test_matches_float64_reference_with_negative_scales(weight_decay):
    # Gradients fed from outside with a drift against the base's motion: S goes negative, the
    # clip at 0 pins the weights to the reference, and then S recovers.
    params = make_params(seed=3)
    n = sum(p.numel() for p in params)
    rng = np.random.default_rng(2)
    optimizer = TRAC(torch.optim.SGD(params, lr=0.05))
    reference = NumpyTRACWithSGD(flat(params), lr=0.05)
    direction = rng.normal(size=n)
    scales = []
    for t in range(600):
        optimizer.param_groups[0]["weight_decay"] = reference.weight_decay = weight_decay(t)
        sign = 1.0 if (t // 60) % 2 == 0 else -1.0
        g = 0.5 * sign * direction + rng.normal(size=n)
        set_grads(params, g)
        optimizer.step()
        reference.step(g)
        np.testing.assert_allclose(flat(params), reference.theta, rtol=1e-9, atol=1e-12)
        assert optimizer.scale == pytest.approx(reference.scale, rel=1e-9, abs=1e-18)
        scales.append(optimizer.scale)
    assert min(scales) < 0 and max(scales) > 0.5
    assert sum(s < 0 for s in scales) > 100
    # clipped_steps counts the steps whose new S was clipped at 0; it travels with the state
    assert optimizer.clipped_steps == sum(s < 0 for s in scales)
    assert optimizer.state_dict()["clipped_steps"] == optimizer.clipped_steps
    again = TRAC(torch.optim.SGD(make_params(seed=3), lr=0.05))
    again.load_state_dict(optimizer.state_dict())
    assert again.clipped_steps == optimizer.clipped_steps


def test_parameters_of_several_dtypes_share_one_scale():
    # TRAC lays out each (device, dtype) separately: this CPU test of mixed dtypes is the path a
    # model split across devices takes. h must sum over all of them, and each keeps its dtype.
    params = make_params(seed=5)
    params[0].data = params[0].data.float()  # 12 of the 25 weights in float32
    n = sum(p.numel() for p in params)
    rng = np.random.default_rng(6)
    optimizer = TRAC(torch.optim.SGD(params, lr=0.05))
    reference = NumpyTRACWithSGD(flat(params).astype(np.float64), lr=0.05)
    direction = rng.normal(size=n)
    scales = []
    for t in range(240):
        sign = 1.0 if (t // 60) % 2 == 0 else -1.0
        g = 0.5 * sign * direction + rng.normal(size=n)
        set_grads(params, g)
        optimizer.step()
        reference.step(g)
        # float32 rounding of half the weights, not a missing term of h, is the difference.
        np.testing.assert_allclose(flat(params).astype(np.float64), reference.theta, rtol=1e-4, atol=1e-5)
        assert optimizer.scale == pytest.approx(reference.scale, rel=1e-4)
        scales.append(optimizer.scale)
    assert [p.dtype for p in params] == [torch.float32, torch.float64, torch.float64]
    assert max(scales) > 0.5 and min(scales) < 0  # the float32 block's share of h matters


def test_tuners_match_closed_form_for_a_constant_h():
    params = make_params()
    optimizer = TRAC(torch.optim.SGD(params, lr=0.1))
    betas = np.array(BETAS)
    h = 0.37
    for k in range(1, 60):
        optimizer._update_tuners(h)
        v = h**2 * (1 - betas ** (2 * k)) / (1 - betas**2)
        sigma = -h * (1 - betas**k) / (1 - betas)
        expected = (EPS / erfi(1 / math.sqrt(2))) * erfi(sigma / (np.sqrt(2 * v) + EPS))
        np.testing.assert_allclose(optimizer._v, v, rtol=1e-9)  # 1 - beta^2 cancels in the closed form
        np.testing.assert_allclose(optimizer._sigma, sigma, rtol=1e-9)
        assert optimizer.scale == pytest.approx(expected.sum(), rel=1e-9)
    # k = 1: every tuner's output is -eps * sign(h), up to the eps guard in the denominator.
    fresh = TRAC(torch.optim.SGD(make_params(), lr=0.1))
    fresh._update_tuners(-2.5)
    assert fresh.scale == pytest.approx(len(BETAS) * EPS, rel=1e-6)


def test_first_step_keeps_the_weights_at_the_reference():
    # h_1 = <g, theta_base_1 - theta_ref> = 0, so S_1 = 0 and theta_1 = theta_ref exactly.
    torch.manual_seed(0)
    model = torch.nn.Linear(4, 3)
    adam = torch.optim.Adam(model.parameters(), lr=0.1)
    for _ in range(5):  # warm start: the reference is wherever Adam got to
        adam.zero_grad()
        model(torch.randn(8, 4)).pow(2).sum().backward()
        adam.step()
    reference = [p.detach().clone() for p in model.parameters()]
    optimizer = TRAC(adam)
    optimizer.zero_grad()
    model(torch.randn(8, 4)).pow(2).sum().backward()
    optimizer.step()
    assert optimizer.scale == 0.0
    for p, r in zip(model.parameters(), reference):
        assert torch.equal(p, r)
    base_iterate = optimizer.state_dict()["base_iterate"]
    assert any(not torch.equal(b, r) for b, r in zip(base_iterate, reference))


@pytest.mark.parametrize("weight_decay", [0.0, 0.1])
def test_base_iterate_is_plain_adams(weight_decay):
    # The base optimizer sees the g_t sequence and nothing else: its iterate equals plain AdamW's,
    # however small S is (the reference package shrinks it by S / (S + eps)). With weight decay
    # the base steps a stored theta_base: bit for bit. Without, it steps theta_base - theta_ref,
    # which rounds differently: equal to float32 rounding.
    params = make_params(dtype=torch.float32)
    twins = [torch.nn.Parameter(p.detach().clone()) for p in params]
    optimizer = TRAC(torch.optim.AdamW(params, lr=1e-2, weight_decay=weight_decay))
    adamw = torch.optim.AdamW(twins, lr=1e-2, weight_decay=weight_decay)
    rng = np.random.default_rng(0)
    n = sum(p.numel() for p in params)
    for _ in range(50):
        g = rng.normal(size=n).astype(np.float32)
        set_grads(params, g)
        set_grads(twins, g)
        optimizer.step()
        adamw.step()
    for b, twin in zip(optimizer.state_dict()["base_iterate"], twins):
        if weight_decay:
            assert torch.equal(b, twin)
        else:
            torch.testing.assert_close(b, twin.detach(), rtol=0, atol=1e-6)
    # Without weight decay TRAC keeps no copy of theta_base: that is the point of the displacement.
    assert all(block.base is None for block in optimizer._blocks) == (weight_decay == 0)


def run_fixed_gradient(steps, dtype, gradient_for_step):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2)).to(DEVICE, dtype)
    optimizer = TRAC(torch.optim.Adam(model.parameters(), lr=1e-2))
    scales = []
    for t in range(steps):
        for i, p in enumerate(model.parameters()):
            p.grad = gradient_for_step(t, i, p).to(DEVICE)
        optimizer.step()
        scales.append(optimizer.scale)
        if t % 1000 == 0 or t == steps - 1:
            assert all(torch.isfinite(p).all() for p in model.parameters()), f"non-finite weight at step {t}"
    assert all(math.isfinite(s) for s in scales)
    return model, optimizer, scales


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_20000_steps_of_one_gradient_stay_finite_and_recover(dtype):
    gen = torch.Generator().manual_seed(5)
    fixed = [torch.randn(p_shape, generator=gen) for p_shape in [(8, 6), (8,), (2, 8), (2,)]]
    steps, flip_at = 20_000, 17_000

    def gradient(t, i, p):
        sign = 1.0 if t < flip_at else -1.0
        return (sign * fixed[i]).to(dtype)

    model, optimizer, scales = run_fixed_gradient(steps, dtype, gradient)
    # sigma / sqrt(2 v) grows like sqrt(t / 2): past erfi's float64 range without the bound.
    arg = np.asarray(optimizer._sigma) / np.sqrt(2 * np.asarray(optimizer._v))
    bound = optimizer._tuner_gain * erfi(trac.MAX_ERFI_ARG) * len(BETAS)
    assert max(scales) <= bound * (1 + 1e-12)
    assert max(scales) > 1e3  # the saturated regime was reached
    # Once the gradient turns, the scale leaves the bound: the tuner state kept evolving.
    assert scales[-1] < 0.5 * scales[flip_at - 1]
    assert np.all(np.isfinite(arg))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_from_1e_minus_30_to_1e30_stay_finite(dtype):
    rng = np.random.default_rng(7)
    magnitudes = 10.0 ** rng.uniform(-30, 30, size=3000)

    def gradient(t, i, p):
        signs = torch.from_numpy(rng.choice([-1.0, 1.0], size=tuple(p.shape)))
        return (signs * magnitudes[t]).to(dtype)

    run_fixed_gradient(3000, dtype, gradient)


def test_float32_overflow_of_h_falls_back_to_float64():
    # With SGD a 1e30 gradient moves the base by 1e30, so the next <g, delta> is ~1e60: far
    # beyond float32, yet every weight stays a finite float32.
    params = [torch.nn.Parameter(torch.zeros(4, dtype=torch.float32))]
    optimizer = TRAC(torch.optim.SGD(params, lr=1.0))
    for _ in range(20):
        params[0].grad = torch.full((4,), 1e30)
        optimizer.step()
        assert math.isfinite(optimizer.scale)
        assert torch.isfinite(params[0]).all()
    assert optimizer.scale != 0.0


def test_all_zero_gradients_change_nothing():
    params = make_params(dtype=torch.float32)
    start = [p.detach().clone() for p in params]
    optimizer = TRAC(torch.optim.Adam(params, lr=1e-2))
    for _ in range(200):
        for p in params:
            p.grad = torch.zeros_like(p)
        optimizer.step()
    assert optimizer.scale == 0.0
    for p, s in zip(params, start):
        assert torch.equal(p, s)


def test_zero_gradients_after_training_stay_finite():
    def gradient(t, i, p):
        return torch.randn(p.shape) if t < 300 else torch.zeros(p.shape)

    run_fixed_gradient(5000, torch.float32, gradient)


def train_steps(model, optimizer, steps, seed):
    gen = torch.Generator().manual_seed(seed)
    device = next(model.parameters()).device
    for _ in range(steps):
        x = torch.randn(16, 5, generator=gen).to(device)
        y = torch.randn(16, 1, generator=gen).to(device)
        optimizer.zero_grad()
        torch.nn.functional.mse_loss(model(x), y).backward()
        optimizer.step()


def make_model():
    return torch.nn.Sequential(torch.nn.Linear(5, 32), torch.nn.ReLU(), torch.nn.Linear(32, 1)).to(DEVICE)


@pytest.mark.parametrize("weight_decay", [0.0, 0.1])
def test_checkpoint_resume_is_bit_for_bit(tmp_path, weight_decay):
    torch.manual_seed(0)
    model = make_model()
    optimizer = TRAC(torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=weight_decay))
    train_steps(model, optimizer, 40, seed=1)
    path = tmp_path / "ckpt.pt"
    torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict()}, path)
    train_steps(model, optimizer, 40, seed=2)

    torch.manual_seed(123)  # a different init: everything must come from the checkpoint
    resumed_model = make_model()
    resumed = TRAC(torch.optim.AdamW(resumed_model.parameters(), lr=1e-2, weight_decay=weight_decay))
    checkpoint = torch.load(path, weights_only=True)
    resumed_model.load_state_dict(checkpoint["model"])
    resumed.load_state_dict(checkpoint["optimizer"])
    train_steps(resumed_model, resumed, 40, seed=2)

    assert resumed.scale == optimizer.scale
    assert optimizer.scale != 0.0
    for a, b in zip(model.parameters(), resumed_model.parameters()):
        assert torch.equal(a, b)
    assert_same_state(optimizer.state_dict(), resumed.state_dict())


def assert_same_state(a, b):
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            assert_same_state(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same_state(x, y)
    else:
        assert a == b


def test_load_state_dict_rejects_other_betas():
    model = make_model()
    state = TRAC(torch.optim.Adam(model.parameters())).state_dict()
    other = TRAC(torch.optim.Adam(model.parameters()), betas=(0.9, 0.99))
    with pytest.raises(ValueError, match="betas"):
        other.load_state_dict(state)


def test_is_an_optimizer_sharing_the_base_param_groups():
    model = make_model()
    base = torch.optim.Adam(model.parameters(), lr=1e-2)
    optimizer = TRAC(base)
    assert isinstance(optimizer, torch.optim.Optimizer)
    assert optimizer.param_groups is base.param_groups
    optimizer.param_groups[0]["lr"] = 3e-3  # CleanRL-style annealing
    assert base.param_groups[0]["lr"] == 3e-3
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=2, gamma=0.5)
    for _ in range(4):
        train_steps(model, optimizer, 1, seed=0)
        scheduler.step()
    assert base.param_groups[0]["lr"] == pytest.approx(3e-3 * 0.25)
    optimizer.zero_grad()
    assert all(p.grad is None for p in model.parameters())


def test_several_groups_and_a_parameter_without_gradient():
    torch.manual_seed(0)
    model = make_model()
    frozen = torch.nn.Parameter(torch.randn(3))
    groups = [
        {"params": list(model[0].parameters()), "lr": 1e-2},
        {"params": list(model[2].parameters()) + [frozen], "lr": 1e-3},
    ]
    optimizer = TRAC(torch.optim.Adam(groups))
    frozen_before = frozen.detach().clone()
    first_before = [p.detach().clone() for p in model.parameters()]
    train_steps(model, optimizer, 30, seed=4)  # frozen takes no part in the loss: grad stays None
    assert frozen.grad is None
    assert torch.equal(frozen, frozen_before)
    assert all(not torch.equal(a, b) for a, b in zip(model.parameters(), first_before))
    state = optimizer.state_dict()
    assert len(state["reference"]) == len(state["base_iterate"]) == 5


def test_add_param_group_reaches_the_base():
    model = make_model()
    base = torch.optim.Adam(model[0].parameters(), lr=1e-2)
    optimizer = TRAC(base)
    optimizer.add_param_group({"params": list(model[2].parameters()), "lr": 1e-3})
    assert len(base.param_groups) == 2
    before = [p.detach().clone() for p in model[2].parameters()]
    train_steps(model, optimizer, 10, seed=0)
    # S is still of the order of eps after 10 steps, so look at the base iterate, not the weights.
    base_iterate = optimizer.state_dict()["base_iterate"]
    assert len(base_iterate) == 4
    assert all(not torch.equal(a, b) for a, b in zip(base_iterate[2:], before))
    assert all(p in base.state for p in model[2].parameters())


def test_rejects_bad_arguments():
    model = make_model()
    with pytest.raises(TypeError):
        TRAC(model.parameters())
    with pytest.raises(ValueError):
        TRAC(torch.optim.Adam(model.parameters()), betas=(0.9, 1.0))
    with pytest.raises(ValueError):
        TRAC(torch.optim.Adam(model.parameters()), eps=0.0)


def test_closure_is_evaluated_and_returned():
    model = make_model()
    optimizer = TRAC(torch.optim.Adam(model.parameters(), lr=1e-2))
    x, y = torch.randn(8, 5), torch.randn(8, 1)

    def closure():
        optimizer.zero_grad()
        loss = torch.nn.functional.mse_loss(model(x), y)
        loss.backward()
        return loss

    losses = [optimizer.step(closure).item() for _ in range(30)]
    assert losses[-1] < losses[0]


# ---------------------------------------------------------------- what users do to an optimizer


def test_param_groups_stay_the_bases_after_load_state_dict():
    model = make_model()
    optimizer = TRAC(torch.optim.Adam(model.parameters(), lr=1e-2))
    train_steps(model, optimizer, 5, seed=0)
    resumed = TRAC(torch.optim.Adam(make_model().parameters(), lr=1e-2))
    resumed.load_state_dict(optimizer.state_dict())  # torch's load replaces the base's list of groups
    assert resumed.param_groups is resumed.base.param_groups
    resumed.param_groups[0]["lr"] = 5e-3
    assert resumed.base.param_groups[0]["lr"] == 5e-3
    scheduler = torch.optim.lr_scheduler.StepLR(resumed, step_size=1, gamma=0.5)
    resumed.step()  # no gradients yet: a no-op, but the scheduler wants a step before its own
    scheduler.step()
    assert resumed.base.param_groups[0]["lr"] == pytest.approx(2.5e-3)


def test_weights_loaded_after_wrapping_are_refused_until_the_reference_is_reset():
    torch.manual_seed(0)
    model, pretrained = make_model(), make_model()
    optimizer = TRAC(torch.optim.Adam(model.parameters(), lr=1e-2))
    train_steps(model, optimizer, 20, seed=0)
    model.load_state_dict(pretrained.state_dict())  # writes into TRAC's buffers, which step 5 would overwrite
    with pytest.raises(RuntimeError, match="changed in place.*reset_reference"):
        train_steps(model, optimizer, 1, seed=1)
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), pretrained.parameters()))  # nothing undone
    optimizer.reset_reference()
    assert optimizer.scale == 0.0
    train_steps(model, optimizer, 1, seed=1)  # S_1 = 0: the first step keeps the new reference exactly
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), pretrained.parameters()))
    train_steps(model, optimizer, 20, seed=2)
    assert optimizer.scale != 0.0 and all(torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.parametrize("replace", ["double", "assign data"])
def test_replaced_parameters_are_refused_with_one_clear_error(replace):
    model = make_model()
    optimizer = TRAC(torch.optim.Adam(model.parameters(), lr=1e-2))
    train_steps(model, optimizer, 3, seed=0)
    if replace == "double":
        model.double()
    else:
        model[0].weight.data = model[0].weight.data.clone()
    with pytest.raises(RuntimeError, match="data was replaced"):
        optimizer.step()
    if replace == "assign data":
        optimizer.reset_reference()  # the same dtype: TRAC restarts from the weights as they are
        train_steps(model, optimizer, 3, seed=1)
        assert model[0].weight.data_ptr() == optimizer._blocks[0].theta_views[0].data_ptr()


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
@pytest.mark.parametrize("weight_decay", [0.0, 0.1])
def test_a_nonfinite_gradient_skips_the_whole_step(bad, weight_decay):
    torch.manual_seed(0)
    model = make_model()
    optimizer = TRAC(torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=weight_decay))
    train_steps(model, optimizer, 30, seed=0)
    weights = [p.detach().clone() for p in model.parameters()]
    state = optimizer.state_dict()
    for p in model.parameters():
        p.grad = torch.randn_like(p)
    model[2].bias.grad[0] = bad
    optimizer.step()
    assert optimizer.nonfinite_steps == 1
    assert all(torch.equal(p, w) for p, w in zip(model.parameters(), weights))
    after = optimizer.state_dict()
    after["nonfinite_steps"] = state["nonfinite_steps"]
    assert_same_state(after, state)  # Adam's moments and step count, the tuners, the iterates
    train_steps(model, optimizer, 30, seed=1)
    assert all(torch.isfinite(p).all() for p in model.parameters()) and math.isfinite(optimizer.scale)
    assert optimizer.state_dict()["nonfinite_steps"] == 1


def test_a_nonfinite_first_gradient_is_skipped_too():
    model = make_model()
    optimizer = TRAC(torch.optim.Adam(model.parameters(), lr=1e-2))
    for p in model.parameters():
        p.grad = torch.full_like(p, float("nan"))
    optimizer.step()  # delta is 0 here: h = <NaN, 0> is still NaN
    assert optimizer.nonfinite_steps == 1 and optimizer.base.state == {}


def test_load_state_dict_that_does_not_fit_changes_nothing():
    torch.manual_seed(0)
    source = torch.nn.Sequential(torch.nn.Linear(5, 32), torch.nn.ReLU(), torch.nn.Linear(32, 1))
    saved = TRAC(torch.optim.Adam(source.parameters(), lr=1e-1))
    train_steps(source, saved, 5, seed=0)
    target = torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.ReLU(), torch.nn.Linear(16, 1))
    optimizer = TRAC(torch.optim.Adam(target.parameters(), lr=1e-3))  # same number of tensors, other shapes
    train_steps(target, optimizer, 5, seed=0)
    before = optimizer.state_dict()
    with pytest.raises(ValueError, match=r"reference\[0\] is \(32, 5\), the parameter is \(16, 5\)"):
        optimizer.load_state_dict(saved.state_dict())
    assert_same_state(optimizer.state_dict(), before)
    assert optimizer.param_groups[0]["lr"] == 1e-3
    incomplete = saved.state_dict()
    del incomplete["displacement"]
    with pytest.raises(ValueError, match="not a TRAC state: it lacks displacement"):
        saved.load_state_dict(incomplete)


def test_a_base_that_needs_a_closure_is_refused_and_an_empty_group_is_a_no_op():
    model = make_model()
    with pytest.raises(TypeError, match="cannot wrap LBFGS"):
        TRAC(torch.optim.LBFGS(model.parameters()))
    empty = TRAC(torch.optim.Adam([{"params": []}], lr=1e-3))
    assert empty.step() is None and empty.scale == 0.0
    assert empty.param_groups is empty.base.param_groups and empty.state_dict()["reference"] == []


def torch_save_and_load(objects, tmp_path):
    torch.save(objects, tmp_path / "whole.pt")
    return torch.load(tmp_path / "whole.pt", weights_only=False)


WHOLE_OBJECT_COPIES = {
    "copy.deepcopy": lambda objects, tmp_path: copy.deepcopy(objects),
    "torch.save": torch_save_and_load,
    "pickle": lambda objects, tmp_path: pickle.loads(pickle.dumps(objects)),
}


@pytest.mark.parametrize("weight_decay", [0.0, 0.1], ids=["displacement stepped", "stored base iterate"])
@pytest.mark.parametrize("copy_of", WHOLE_OBJECT_COPIES.values(), ids=WHOLE_OBJECT_COPIES.keys())
def test_a_copied_or_unpickled_trac_steps_on_bit_for_bit(tmp_path, copy_of, weight_decay):
    torch.manual_seed(0)
    model = make_model()
    optimizer = TRAC(torch.optim.Adam(model.parameters(), lr=1e-2, weight_decay=weight_decay))
    train_steps(model, optimizer, 40, seed=1)
    weights_at_copy = [p.detach().clone() for p in model.parameters()]
    copied_model, copied = copy_of((model, optimizer), tmp_path)
    assert all(a is b for a, b in zip(copied.param_groups[0]["params"], copied_model.parameters()))

    train_steps(copied_model, copied, 40, seed=2)  # the copy first: the original must not move meanwhile
    assert all(torch.equal(p, w) for p, w in zip(model.parameters(), weights_at_copy))
    assert any(not torch.equal(p, w) for p, w in zip(copied_model.parameters(), weights_at_copy))
    train_steps(model, optimizer, 40, seed=2)

    assert copied.scale == optimizer.scale and optimizer.scale != 0.0
    for a, b in zip(model.parameters(), copied_model.parameters()):
        assert torch.equal(a, b)
    assert_same_state(optimizer.state_dict(), copied.state_dict())  # Adam's moments, the iterates, v and sigma


def test_copying_weights_changed_behind_tracs_back_is_refused():
    model = make_model()
    optimizer = TRAC(torch.optim.Adam(model.parameters(), lr=1e-2))
    train_steps(model, optimizer, 3, seed=0)
    with torch.no_grad():
        model[0].bias.add_(1.0)  # a copy would carry an edit that its next step undoes
    with pytest.raises(RuntimeError, match="changed in place.*reset_reference"):
        copy.deepcopy((model, optimizer))


def test_a_state_of_another_base_is_refused_before_anything_changes():
    torch.manual_seed(0)
    adam_model, model = make_model(), make_model()
    saved = TRAC(torch.optim.Adam(adam_model.parameters(), lr=1e-2))
    train_steps(adam_model, saved, 5, seed=0)
    optimizer = TRAC(torch.optim.SGD(model.parameters(), lr=1e-2, momentum=0.9))
    train_steps(model, optimizer, 5, seed=0)
    before, weights = optimizer.state_dict(), [p.detach().clone() for p in model.parameters()]
    state = saved.state_dict()
    with pytest.raises(ValueError, match="base is Adam, this TRAC's base is SGD"):
        optimizer.load_state_dict(state)
    del state["base_class"]  # as saved before TRAC recorded its base's class: judged by the groups' keys
    with pytest.raises(ValueError, match="not this TRAC's SGD: its parameter groups lack dampening, momentum, nest"):
        optimizer.load_state_dict(state)
    assert_same_state(optimizer.state_dict(), before)
    assert all(torch.equal(p, w) for p, w in zip(model.parameters(), weights))
    train_steps(model, optimizer, 1, seed=1)  # still steps: torch's load would have left a KeyError here
    resumed = TRAC(torch.optim.Adam(make_model().parameters(), lr=1e-2))
    resumed.load_state_dict(state)  # such an older state still loads into its own kind
    assert_same_state(resumed.state_dict(), saved.state_dict())


def test_an_infinite_eps_is_refused():
    with pytest.raises(ValueError, match="eps must be positive and finite"):
        TRAC(torch.optim.Adam(make_model().parameters()), eps=math.inf)


def test_complex_parameters_are_refused_at_construction():
    weight = torch.nn.Parameter(torch.zeros(3, dtype=torch.complex64))
    with pytest.raises(TypeError, match="TRAC needs real parameters, got one of torch.complex64"):
        TRAC(torch.optim.Adam([weight]))


def test_a_parameter_given_twice_is_refused_at_construction():
    weight = torch.nn.Parameter(torch.zeros(3))
    with pytest.warns(UserWarning, match="duplicate"):  # torch itself only warns
        base = torch.optim.Adam([weight, weight])
    with pytest.raises(ValueError, match="a parameter is given twice"):
        TRAC(base)


def test_a_sparse_gradient_is_refused_at_the_first_step_changing_nothing():
    embedding = torch.nn.Embedding(10, 4, sparse=True)
    optimizer = TRAC(torch.optim.SGD(embedding.parameters(), lr=0.1))
    before = embedding.weight.detach().clone()
    embedding(torch.tensor([1, 2])).sum().backward()
    with pytest.raises(RuntimeError, match="TRAC needs dense gradients, got a sparse one"):
        optimizer.step()
    assert torch.equal(embedding.weight.detach(), before) and optimizer.scale == 0.0


def test_betas_given_as_an_iterator_are_read_once():
    # The range check used to consume an iterator, leaving zero tuners: S stayed 0 and the weights never moved.
    torch.manual_seed(0)
    model = make_model()
    twin = copy.deepcopy(model)
    from_iterator = TRAC(torch.optim.Adam(model.parameters(), lr=1e-2), betas=iter([0.9, 0.99]))
    from_tuple = TRAC(torch.optim.Adam(twin.parameters(), lr=1e-2), betas=(0.9, 0.99))
    assert from_iterator.betas == (0.9, 0.99)
    train_steps(model, from_iterator, 20, seed=0)
    train_steps(twin, from_tuple, 20, seed=0)
    assert from_iterator.scale == from_tuple.scale != 0.0
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), twin.parameters()))
    for betas in (iter([]), "0.9", [0.9, None]):
        with pytest.raises(ValueError, match="betas must be"):
            TRAC(torch.optim.Adam(make_model().parameters()), betas=betas)


def test_a_maximizing_base_gets_the_tuners_sign_right():
    # Adam(maximize=True) climbs the loss: TRAC on it must step exactly as TRAC on plain Adam with the negated
    # gradient (it used to feed h with the wrong sign: S went far below 0 and the weights stayed at the reference).
    climbing, descending = make_params(), make_params()
    up = TRAC(torch.optim.Adam(climbing, lr=1e-2, maximize=True))
    down = TRAC(torch.optim.Adam(descending, lr=1e-2))
    gen = np.random.default_rng(0)
    n = sum(p.numel() for p in climbing)
    target = gen.normal(size=n)
    for _ in range(300):
        reward_gradient = target - flat(climbing) + 0.1 * gen.normal(size=n)  # of -||theta - target||^2 / 2
        set_grads(climbing, reward_gradient)
        set_grads(descending, -reward_gradient)
        up.step()
        down.step()
    assert up.scale == down.scale and up.scale > 0 and up.clipped_steps == down.clipped_steps < 10
    assert np.array_equal(flat(climbing), flat(descending))
    assert np.linalg.norm(flat(climbing) - target) < np.linalg.norm(flat(make_params()) - target) / 2
    # Groups that disagree are refused: at construction, in add_param_group, and at a step that changes nothing.
    params = make_params()
    with pytest.raises(ValueError, match="same maximize"):
        TRAC(torch.optim.Adam([{"params": params[:1], "maximize": True}, {"params": params[1:]}]))
    optimizer = TRAC(torch.optim.Adam(params[:1], maximize=True))
    with pytest.raises(ValueError, match="same maximize"):
        optimizer.add_param_group({"params": params[1:], "maximize": False})
    optimizer = TRAC(torch.optim.Adam([{"params": params[:1]}, {"params": params[1:]}], lr=1e-2))
    optimizer.param_groups[1]["maximize"] = True
    set_grads(params, np.ones(n))
    before = flat(params)
    with pytest.raises(ValueError, match="same maximize"):
        optimizer.step()
    assert np.array_equal(flat(params), before) and optimizer.base.state == {}


def mixed_dtype_params(seed):
    gen = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(3, 2, generator=gen, dtype=dtype)) for dtype in (torch.float32, torch.float64)] + [
        torch.nn.Parameter(torch.randn(3, 2, generator=gen))
    ]


def step_with_grads(params, optimizer, steps, seed):
    """Steps on the loss ||theta - 1||^2 / 2 with noise in its gradient."""
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        for p in params:
            p.grad = (p.detach().double() - 1 + 0.1 * torch.randn(p.shape, generator=gen, dtype=torch.float64)).to(p.dtype)
        optimizer.step()


def test_a_state_saved_after_add_param_group_loads_into_a_trac_built_with_both_groups():
    # Mixed dtypes: grown with add_param_group, TRAC lays out [float32 a], [float64 b], [float32 c]; built with both
    # groups, [float32 a, c], [float64 b]. The state used to list the tensors in that layout, so the load put b's
    # reference and displacement into c's slots and c's into b's.
    grown_params = mixed_dtype_params(0)
    grown = TRAC(torch.optim.Adam(grown_params[:2], lr=1e-1))
    grown.add_param_group({"params": grown_params[2:]})
    step_with_grads(grown_params, grown, 5, seed=1)
    state = copy.deepcopy(grown.state_dict())  # torch's base state_dict shares its step tensors with the live optimizer
    assert [tuple(t.dtype for t in state[key]) for key in ("reference", "displacement")] == [
        (torch.float32, torch.float64, torch.float32)
    ] * 2
    built_params = [torch.nn.Parameter(p.detach().clone()) for p in grown_params]
    built = TRAC(torch.optim.Adam([{"params": built_params[:2]}, {"params": built_params[2:]}], lr=1e-1))
    built.load_state_dict(state)
    for key in ("reference", "base_iterate", "displacement"):
        assert_same_state(built.state_dict()[key], state[key])
    # On: the same steps up to rounding (h adds its dots in another order). The swapped slots were 1.8 off after 5.
    step_with_grads(grown_params, grown, 20, seed=2)
    step_with_grads(built_params, built, 20, seed=2)
    assert built.scale == pytest.approx(grown.scale, rel=1e-6) and grown.scale != 0.0
    assert all(torch.allclose(a.double(), b.double(), atol=1e-8) for a, b in zip(grown_params, built_params))
    # A state saved before TRAC recorded its order lists the tensors in its own layout, and still loads as saved.
    again_params = [torch.nn.Parameter(p.detach().clone()) for p in grown_params]
    again = TRAC(torch.optim.Adam(again_params[:2], lr=1e-1))
    again.add_param_group({"params": again_params[2:]})
    old = copy.deepcopy(grown.state_dict())
    del old["order"]
    old = {**old, **{key: [old[key][i] for i in (0, 1, 2)] for key in ("reference", "base_iterate", "displacement")}}
    again.load_state_dict(old)
    step_with_grads(grown_params, grown, 3, seed=3)
    step_with_grads(again_params, again, 3, seed=3)
    assert all(torch.equal(a, b) for a, b in zip(grown_params, again_params))
