# trac.py: TRAC, from the reference implementation of "Fast TRAC" for lifelong RL. Copy this file freely;
# keep these lines (the license and the citation) with it.
#
# SPDX-License-Identifier: MIT
#
# MIT License
#
# Copyright (c) 2026 the TRAC lifelong RL authors
#
# Permission is hereby granted, free of charge, to any person obtaining a copy
# of this software and associated documentation files (the "Software"), to deal
# in the Software without restriction, including without limitation the rights
# to use, copy, modify, merge, publish, distribute, sublicense, and/or sell
# copies of the Software, and to permit persons to whom the Software is
# furnished to do so, subject to the following conditions:
#
# The above copyright notice and this permission notice shall be included in all
# copies or substantial portions of the Software.
#
# THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR
# IMPLIED, INCLUDING BUT NOT LIMITED TO THE WARRANTIES OF MERCHANTABILITY,
# FITNESS FOR A PARTICULAR PURPOSE AND NONINFRINGEMENT. IN NO EVENT SHALL THE
# AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM, DAMAGES OR OTHER
# LIABILITY, WHETHER IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM,
# OUT OF OR IN CONNECTION WITH THE SOFTWARE OR THE USE OR OTHER DEALINGS IN THE
# SOFTWARE.
#
# If you use TRAC, please cite the paper:
#
#   @inproceedings{muppidi2024fasttrac,
#     title     = {Fast {TRAC}: A Parameter-Free Optimizer for Lifelong Reinforcement Learning},
#     author    = {Muppidi, Aneesh and Zhang, Zhiyu and Yang, Heng},
#     booktitle = {Advances in Neural Information Processing Systems},
#     volume    = {37},
#     year      = {2024},
#     url       = {https://openreview.net/forum?id=QEaHE4TUgc}
#   }

"""TRAC: a parameter-free meta-optimizer for lifelong learning (Muppidi, Zhang, Yang; NeurIPS 2024).

    from trac import TRAC
    optimizer = TRAC(torch.optim.Adam(model.parameters(), lr=1e-3))
    optimizer.zero_grad(); loss.backward(); optimizer.step()
    optimizer.scale                      # S, before the clip at 0
    optimizer.clipped_steps              # steps whose S was below 0, so the weights sat at theta_ref

TRAC wraps a ``torch.optim`` optimizer, the *base* (Adam in the paper), and runs the network at
theta_ref + max(S, 0) (theta_base - theta_ref): theta_ref is the weights when TRAC is built,
theta_base the base optimizer's own iterate, and the scale S the sum of n one-dimensional erfi
"tuners", one per discount factor beta_j. One step t, given g_t, the gradient at theta_t. The
steps are the labels of the code in TRAC.step; the right column names the line of the paper's
Algorithm 1 (TRAC) or Algorithm 2 (the 1D tuner, one copy per beta_j) that each one is:

    1. theta_base_{t+1} = Base(theta_base_t, g_t)      Alg. 1, the base update: Base sees g_t alone
    2. h_t = <g_t, theta_base_t - theta_ref>           Alg. 1, the tuners' input h_t (departs: below)
    3. for each j:  v_j     <- beta_j^2 v_j + h_t^2    Alg. 2, the update of v
                    sigma_j <- beta_j sigma_j - h_t    Alg. 2, the update of sigma
                    s_j      = eps / erfi(1/sqrt 2) * erfi(sigma_j / (sqrt(2 v_j) + eps))
                                                       Alg. 2, the tuner's output
    4. S_{t+1} = sum_j s_j                             Alg. 1, the sum of the n tuners' outputs
    5. theta_{t+1} = theta_ref + max(S_{t+1}, 0) (theta_base_{t+1} - theta_ref)
                                                       Alg. 1, the new weights (the clip: below)

Step 2 runs first in the code: it reads theta_base_t, which the base step overwrites. v_j and
sigma_j start at 0 (Alg. 2's initialization), so S_1 = 0 and theta_1 = theta_ref.

Where this departs from the paper's formulas and from the authors' code (the package trac-optimizer):
- h_t: the paper writes <g_t, theta_t - theta_ref>, S_t times the derivative; we take the
  derivative, as the authors' code does.
- The clip at 0 in step 5 is the authors' code's; the paper's formula has none.
- betas: the paper takes each beta_j in (0, 1]; we take [0, 1). beta = 1 (a tuner that never
  forgets) is refused because the bounds below need beta < 1: |h| <= MAX_ABS_H keeps v below
  MAX_ABS_H^2 / (1 - beta^2) and |sigma| below MAX_ABS_H / (1 - beta) at every step. beta = 0 is
  accepted: a memoryless tuner, whose output is about -eps sign(h_t).
- theta_base is stored (as theta_base - theta_ref), never recovered as (theta_t - theta_ref)/(S_t + eps)
  as the authors' code does: that shrinks it while S ~ eps, and when S is clipped to 0 it discards the
  base iterate, so a clip acts as a reset to theta_ref there. Here S can recover at once (the paper's
  algorithm).
- sigma_j starts at 0 (the paper); the authors' code starts it at 1e-8.
- erfi in float64 (scipy.special.erfi), not the authors' float32 approximation (about 1% off below 1,
  and it overflows near 9.57).

Numerical safety:
- The tuners run in float64 on the host, whatever the parameters' dtype or device.
- erfi(x) grows like exp(x^2). Each tuner's argument is clipped to +-MAX_ERFI_ARG = 6, which
  bounds a tuner's output at +-4.3e6 (S ~ 0.01, as in real runs, is x ~ 4). Only the output
  saturates: v and sigma keep evolving, so once the signal turns the tuner leaves the bound exactly
  as the unclipped one would. |h_t| is clipped to MAX_ABS_H (1e100), so v stays finite.
- A float32 overflow of h_t is recomputed in float64. A non-finite gradient skips the whole step:
  weights, the base's state and the tuners stay as they were, and `nonfinite_steps` counts it.
  (Plain Adam would write the NaN into its moments and weights for good.)

Speed: each device's and dtype's parameters become views of one flat buffer, with the reference
and the displacement in the same layout, so step 5 is one kernel per buffer. For a base whose step
does not depend on where the parameters are (SGD, Adam, AdamW, Adamax, NAdam, RAdam, RMSprop,
Adagrad, each with weight_decay 0) the base steps the displacement theta_base - theta_ref itself;
any other base, or weight decay, steps a stored copy of theta_base. h takes one device-to-host
transfer per device, which is also what keeps TRAC out of CUDA-graph capture: moving the tuners
onto the device in float64 (erfi written as x exp(x^2) times a polynomial in x^2 on the clipped range)
would make the step capturable.
"""

import inspect
import math

import torch
from scipy.special import erfi

MAX_ERFI_ARG = 6.0
MAX_ABS_H = 1e100
# Bases that, without weight decay, move a parameter by an amount computed from its gradient and
# their own state only: stepping theta_base - theta_ref gives the same update as stepping theta_base.
_TRANSLATION_INVARIANT = (
    torch.optim.SGD,
    torch.optim.Adam,
    torch.optim.AdamW,
    torch.optim.Adamax,
    torch.optim.NAdam,
    torch.optim.RAdam,
    torch.optim.RMSprop,
    torch.optim.Adagrad,
)
# Gradients of fewer elements are gathered into one buffer for h: below this size one dot's fixed
# cost (about 3 us on a CPU) outweighs the extra pass over the data.
_GATHER_BELOW = 1 << 16
_STATE_KEYS = ("base", "reference", "base_iterate", "displacement", "v", "sigma", "scale", "betas", "eps", "nonfinite_steps")

__all__ = ["TRAC"]


def _needs_closure(base):
    closure = inspect.signature(base.step).parameters.get("closure")
    return closure is not None and closure.default is inspect.Parameter.empty


class TRAC(torch.optim.Optimizer):
    """TRAC around an existing optimizer ``base``; the reference point is the weights right now.

    ``param_groups`` is the base's own list, so lr schedules and ``param_groups[i]["lr"] = ...``
    act on the base. One scale S is shared by all parameters of all groups.

    Change the weights only through TRAC: ``step()`` refuses weights edited in place since the last
    step (``model.load_state_dict``) and parameters whose data was replaced (``model.to(...)``,
    ``model.double()``). To start from other weights, load them before building TRAC, or call
    ``reset_reference()`` after loading them.

    A base built with ``maximize=True`` climbs its gradient g, so the tuners take -g (every group must agree).

    To save, ``state_dict()`` (it loads with ``weights_only=True``, into a TRAC around the same kind
    of base, its parameters in the same order, however its groups were added). Pickling
    (``torch.save(optimizer)``) and ``copy.deepcopy`` carry everything too; copy or save the model
    in the same call, ``copy.deepcopy((model, optimizer))``, so that the copy steps the copied
    model's parameters.

    Args:
        base: a constructed ``torch.optim.Optimizer`` over the network's parameters.
        betas: discount factors, one tuner each.
        eps: the tuners' numerator constant and denominator guard.
    """

    def __init__(self, base, betas=(0.9, 0.99, 0.999, 0.9999, 0.99999, 0.999999), eps=1e-8):
        if not isinstance(base, torch.optim.Optimizer):
            raise TypeError(f"TRAC wraps a torch.optim.Optimizer, got {type(base).__name__}")
        if isinstance(base, TRAC):
            raise TypeError("TRAC cannot wrap another TRAC")
        if _needs_closure(base):
            raise TypeError(
                f"TRAC cannot wrap {type(base).__name__}: its step() re-evaluates the loss through a "
                "closure at weights it picks, and TRAC runs the network at other weights"
            )
        try:  # read once: an iterator would be used up by the check below, leaving no tuner
            betas = tuple(float(b) for b in betas)
        except (TypeError, ValueError):
            raise ValueError(f"betas must be a sequence of numbers in [0, 1), got {betas!r}") from None
        if not betas or not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(
                f"betas must be a non-empty sequence in [0, 1), got {betas} (a beta of 1 lets a tuner's "
                "state grow without bound)"
            )
        if not 0.0 < eps < math.inf:  # an infinite eps makes every tuner output inf, and the weights NaN
            raise ValueError(f"eps must be positive and finite, got {eps}")
        self.betas = betas
        self._betas_squared = tuple(b * b for b in self.betas)
        self.eps = float(eps)
        # Step 3's constant eps / erfi(1/sqrt 2) (Alg. 2): a tuner's first output is exactly eps in magnitude.
        self._tuner_gain = self.eps / float(erfi(1.0 / math.sqrt(2.0)))
        self.nonfinite_steps = 0
        self.clipped_steps = 0
        # A placeholder group: torch.optim.Optimizer wants one, and param_groups is the base's below.
        super().__init__([{"params": []}], base.defaults)
        self.base = base
        self._blocks = []
        self._h_sign()
        self.reset_reference()

    @property
    def param_groups(self):
        """The base's own list (also after the base's load_state_dict replaced it)."""
        return self.base.param_groups if "base" in self.__dict__ else self.__dict__["_groups_until_base"]

    @param_groups.setter
    def param_groups(self, groups):
        if "base" in self.__dict__:
            self.base.param_groups = groups
        else:  # only torch.optim.Optimizer.__init__, before the base is known
            self.__dict__["_groups_until_base"] = groups

    @property
    def scale(self):
        """The current S: the sum of the tuners' outputs, before the clip at 0."""
        return self._scale

    def reset_reference(self):
        """Make the weights as they are now TRAC's reference point and base iterate, and restart the
        tuners (S = 0), as a new TRAC around the same base would; the base's own state is kept."""
        self._v = [0.0] * len(self.betas)
        self._sigma = [0.0] * len(self.betas)
        self._scale = 0.0
        self._blocks = []
        params = [p for group in self.param_groups for p in group["params"]]
        if len({id(p) for p in params}) < len(params):  # torch only warns; TRAC would lay the weights out twice
            raise ValueError("a parameter is given twice to the base optimizer: pass each parameter once")
        self._register(params)

    def _register(self, params):
        by_kind = {}
        for p in params:
            if p.is_complex():  # the tuners' h = <g, theta_base - theta_ref> is a real inner product
                raise TypeError(f"TRAC needs real parameters, got one of {p.dtype}: view it with torch.view_as_real")
            by_kind.setdefault((p.device, p.dtype), []).append(p)
        self._blocks += [_Block(block_params) for block_params in by_kind.values()]

    def add_param_group(self, param_group):
        # torch.optim.Optimizer.__init__ calls this before self.base exists; later calls grow the base.
        if "base" not in self.__dict__:
            return super().add_param_group(param_group)
        self.base.add_param_group(param_group)
        self._register(self.base.param_groups[-1]["params"])
        self._h_sign()

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        grads = [block.gradients() for block in self._blocks]
        if all(g is None for block_grads in grads for g in block_grads):
            return loss

        # Step 2 (Alg. 1, h_t): h_t = <g_t, theta_base_t - theta_ref>, before step 1 overwrites theta_base_t.
        sign = self._h_sign()
        h = _inner_product(self._blocks, grads)
        if h is None:  # a non-finite gradient: nothing moves
            self.nonfinite_steps += 1
            return loss
        h *= sign

        # Step 1 (Alg. 1, the base update): Base steps theta_base_t with g_t.
        # Pointing the parameters at its storage (the displacement, for a translation-invariant
        # base) lets it step that in place, its state still keyed by the same Parameters.
        translation_invariant = self._translation_invariant()
        for block in self._blocks:
            block.point_parameters_at_base_iterate(translation_invariant)
        self.base.step()

        # Steps 3-4 (Alg. 2 per beta_j, then Alg. 1's sum): the tuners turn h_t into S_{t+1}.
        self._update_tuners(h)
        self.clipped_steps += self._scale < 0.0  # step 5's clip at 0 is about to put the weights at theta_ref

        # Step 5 (Alg. 1, the new weights): theta_{t+1} = theta_ref + max(S_{t+1}, 0) (theta_base_{t+1} - theta_ref)
        weight = max(self._scale, 0.0)
        for block, block_grads in zip(self._blocks, grads):
            block.set_weights(weight, translation_invariant, block_grads)
        return loss

    def _translation_invariant(self):
        # Checked every step: a schedule may turn weight decay on or off mid-run.
        return type(self.base) in _TRANSLATION_INVARIANT and all(
            group.get("weight_decay", 0) == 0 for group in self.param_groups
        )

    def _h_sign(self):
        """-1 for a base that maximizes (it climbs g: the loss it lowers has gradient -g), else 1; checked every
        step, as a group's maximize may change, and refused where the groups disagree (one S serves them all)."""
        maximize = {bool(group.get("maximize", False)) for group in self.param_groups}
        if len(maximize) > 1:
            raise ValueError("TRAC needs every parameter group to have the same maximize: its one S serves them all")
        return -1.0 if True in maximize else 1.0

    def _update_tuners(self, h):
        h = min(max(h, -MAX_ABS_H), MAX_ABS_H)
        h_squared, eps = h * h, self.eps
        # Step 3 (Alg. 2, v and sigma): v_j <- beta_j^2 v_j + h^2,  sigma_j <- beta_j sigma_j - h.
        self._v = v = [beta_squared * v_j + h_squared for beta_squared, v_j in zip(self._betas_squared, self._v)]
        self._sigma = sigma = [beta * sigma_j - h for beta, sigma_j in zip(self.betas, self._sigma)]
        # Steps 3-4 (Alg. 2's output, Alg. 1's sum): S_{t+1} = sum_j eps/erfi(1/sqrt 2) erfi(sigma_j/(sqrt(2 v_j)+eps)).
        total = sum(
            float(erfi(min(max(sigma_j / (math.sqrt(2.0 * v_j) + eps), -MAX_ERFI_ARG), MAX_ERFI_ARG)))
            for sigma_j, v_j in zip(sigma, v)
        )
        self._scale = self._tuner_gain * total

    def _slots(self, state=None):
        """(block, index) of each parameter in the order a state lists them: the base's param_groups' order (the order
        of the base's own state_dict); for a state saved before TRAC recorded it, the blocks' order, as it was saved."""
        in_blocks = [(block, i) for block in self._blocks for i in range(len(block.params))]
        if state is not None and state.get("order") != "param_groups":
            return in_blocks
        where = {id(block.params[i]): (block, i) for block, i in in_blocks}
        ordered = [where.pop(id(p)) for group in self.param_groups for p in group["params"] if id(p) in where]
        return ordered + [slot for slot in in_blocks if id(slot[0].params[slot[1]]) in where]

    def state_dict(self):
        """Everything needed to continue bit for bit: the base's state, reference, base iterate,
        displacement (base iterate - reference) and tuners."""
        slots = self._slots()
        return {
            "base": self.base.state_dict(),
            "base_class": type(self.base).__name__,
            "order": "param_groups",
            "reference": [block.ref_views[i].clone() for block, i in slots],
            "base_iterate": [block.base_iterate_copy(i) for block, i in slots],
            "displacement": [block.delta_views[i].clone() for block, i in slots],
            "v": torch.tensor(self._v, dtype=torch.float64),
            "sigma": torch.tensor(self._sigma, dtype=torch.float64),
            "scale": self._scale,
            "betas": list(self.betas),
            "eps": self.eps,
            "nonfinite_steps": self.nonfinite_steps,
            "clipped_steps": self.clipped_steps,
        }

    def load_state_dict(self, state_dict):
        """Checks everything first (the base's kind included), then loads: a state that does not fit
        changes nothing."""
        self._check_state(state_dict)
        self.base.load_state_dict(state_dict["base"])  # torch checks the groups before it changes anything
        saved = {id(block): [[None] * len(block.params) for _ in range(3)] for block in self._blocks}
        for n, (block, i) in enumerate(self._slots(state_dict)):
            for kind, key in enumerate(("reference", "base_iterate", "displacement")):
                saved[id(block)][kind][i] = state_dict[key][n]
        with torch.no_grad():
            for block in self._blocks:
                block.load(*saved[id(block)])
        self._v = state_dict["v"].double().tolist()
        self._sigma = state_dict["sigma"].double().tolist()
        self._scale = float(state_dict["scale"])
        self.nonfinite_steps = int(state_dict["nonfinite_steps"])
        self.clipped_steps = int(state_dict.get("clipped_steps", 0))  # a state saved before TRAC counted clips: 0

    def _check_state(self, state):
        missing = [key for key in _STATE_KEYS if key not in state]
        if missing:
            raise ValueError(f"not a TRAC state: it lacks {', '.join(missing)}")
        self._check_base(state)
        if list(state["betas"]) != list(self.betas) or state["eps"] != self.eps:
            raise ValueError(
                f"TRAC state has betas={state['betas']}, eps={state['eps']}; "
                f"this TRAC has betas={list(self.betas)}, eps={self.eps}"
            )
        for key in ("v", "sigma"):
            if not isinstance(state[key], torch.Tensor) or state[key].shape != (len(self.betas),):
                raise ValueError(f"TRAC state's {key} must be a tensor of {len(self.betas)} values")
        shapes = [tuple(block.ref_views[i].shape) for block, i in self._slots(state)]
        for key in ("reference", "base_iterate", "displacement"):
            saved = state[key]
            if len(saved) != len(shapes):
                raise ValueError(f"TRAC state's {key} holds {len(saved)} parameters, this TRAC has {len(shapes)}")
            for i, (tensor, shape) in enumerate(zip(saved, shapes)):
                if not isinstance(tensor, torch.Tensor) or tuple(tensor.shape) != shape:
                    found = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor).__name__
                    raise ValueError(f"TRAC state's {key}[{i}] is {found}, the parameter is {shape}")

    def _check_base(self, state):
        # torch's own load takes another kind's state and fails at the next step (Adam's in SGD:
        # KeyError 'momentum'), so the kind is checked here, before anything changes.
        kind, saved = type(self.base).__name__, state["base"]
        groups = saved.get("param_groups") if isinstance(saved, dict) else None
        if not isinstance(groups, list) or not all(isinstance(group, dict) for group in groups) or "state" not in saved:
            raise ValueError("TRAC state's base is not an optimizer's state_dict")
        saved_class = state.get("base_class")
        if saved_class is not None and saved_class != kind:
            raise ValueError(
                f"TRAC state's base is {saved_class}, this TRAC's base is {kind}: load it into a TRAC around {saved_class}"
            )
        # A state saved before TRAC recorded base_class: groups lacking this base's hyperparameters are another kind's.
        needed = {key for group in self.param_groups for key in group} - {"params"}
        lacking = sorted({key for group in groups for key in needed - group.keys()})
        if saved_class is None and lacking:
            raise ValueError(f"TRAC state's base is not this TRAC's {kind}: its parameter groups lack {', '.join(lacking)}")

    def __getstate__(self):
        # torch's Optimizer pickles only defaults, state and param_groups, which would lose the base,
        # the buffers and the tuners. Everything travels but torch's hook registries (its
        # __setstate__ makes new, empty ones, as for any optimizer) and an lr scheduler's wrapper of step.
        return {key: value for key, value in self.__dict__.items() if not key.startswith("_optimizer_") and key != "step"}

    def __repr__(self):
        return f"TRAC(betas={list(self.betas)}, eps={self.eps}, scale={self._scale:.6g},\n  base={self.base!r})"


class _Block:
    """The parameters of one device and dtype, with TRAC's copies of them laid out flat, so that
    step 5 costs one kernel per copy instead of one per parameter tensor.

    The parameters' data become views of ``theta``; ``ref`` and ``delta`` (theta_base - theta_ref)
    hold the same layout, and so does ``base`` (theta_base) while the base needs a stored iterate.
    The layout puts the tensors smaller than _GATHER_BELOW first, so that their gathered gradients
    and ``delta[:small_numel]`` line up for one dot.
    """

    def __init__(self, params):
        self.params = params
        self._lay_out()
        with torch.no_grad():
            self.theta = torch.cat([params[i].detach().reshape(-1) for i in self._layout])
        self.ref = self.theta.clone()
        self.delta = torch.zeros_like(self.theta)
        self.base = None
        self._attach()

    def _lay_out(self):
        self.small = [i for i, p in enumerate(self.params) if p.numel() < _GATHER_BELOW]
        self.large = [i for i, p in enumerate(self.params) if p.numel() >= _GATHER_BELOW]
        self.small_numel = sum(self.params[i].numel() for i in self.small)
        self._layout = self.small + self.large

    def _attach(self):
        """The views of the flat buffers, with the parameters' data pointed at theta's."""
        self.theta_views = self._views(self.theta)
        self.ref_views = self._views(self.ref)
        self.delta_views = self._views(self.delta)
        self.base_views = None if self.base is None else self._views(self.base)
        self.flat_deltas = [view.view(-1) for view in self.delta_views]
        self.small_delta = self.delta[: self.small_numel]
        self.gathered_grads = torch.empty_like(self.small_delta)  # allocated once: large allocations cost page faults
        self._point(self.theta_views)
        self._theta_pointers = [view.data_ptr() for view in self.theta_views]

    # Pickling and deep copy carry the parameters and the flat buffers, and rebuild the views on
    # arrival: plain pickle turns each view into a copy, and a deep-copied Parameter holds a clone.
    def __getstate__(self):
        self.gradients()  # weights changed behind TRAC's back are refused here as step() would refuse them
        return {"params": self.params, "buffers": (self.theta, self.ref, self.delta, self.base)}

    def __setstate__(self, state):
        self.params = state["params"]
        self.theta, self.ref, self.delta, self.base = state["buffers"]
        self._lay_out()
        self._attach()

    def _point(self, views):
        for p, view in zip(self.params, views):
            p.data = view
        # In-place writes to a parameter bump its own version counter (not theta's): ours are
        # through other tensors, so a changed count means someone else wrote the weights.
        self._versions = [p._version for p in self.params]

    def gradients(self):
        """The parameters' gradients, once the parameters are checked to be as TRAC left them."""
        if [p.data_ptr() for p in self.params] != self._theta_pointers:
            raise RuntimeError(
                "a parameter's data was replaced since TRAC was built (model.to(), .double(), "
                "assigning .data): move or convert the model before building its optimizers, "
                "or call reset_reference() to restart TRAC from the weights as they are"
            )
        if [p._version for p in self.params] != self._versions:
            raise RuntimeError(
                "the weights were changed in place since TRAC's last step (model.load_state_dict, "
                "an in-place edit), and TRAC would undo that: call reset_reference() to make them "
                "TRAC's new reference point, or load TRAC's own state with load_state_dict"
            )
        if any(p.grad is not None and p.grad.layout != torch.strided for p in self.params):
            raise RuntimeError(
                "TRAC needs dense gradients, got a sparse one (nn.Embedding(sparse=True), say): use "
                "dense gradients, or torch.optim.SparseAdam without TRAC"
            )
        return [p.grad for p in self.params]

    def point_parameters_at_base_iterate(self, translation_invariant):
        """Before the base step: the parameters become views of theta_base_t (or of the displacement)."""
        if translation_invariant:
            self.base = self.base_views = None  # from now on delta alone carries theta_base
            views = self.delta_views
        else:
            if self.base is None:  # rebuilt once after steps that stepped delta
                self.base = self.ref + self.delta
                self.base_views = self._views(self.base)
            views = self.base_views
        for p, view in zip(self.params, views):
            p.data = view

    def set_weights(self, weight, translation_invariant, grads):
        """Step 5, one kernel per buffer; a parameter without a gradient stays where it is."""
        idle = [(view, view.clone()) for view, g in zip(self.theta_views, grads) if g is None]
        if not translation_invariant:
            torch.sub(self.base, self.ref, out=self.delta)
        torch.add(self.ref, self.delta, alpha=weight, out=self.theta)
        for view, weights_before in idle:
            view.copy_(weights_before)
        self._point(self.theta_views)

    def base_iterate_copy(self, i):
        if self.base is not None:
            return self.base_views[i].clone()
        return self.ref_views[i] + self.delta_views[i]

    def load(self, references, base_iterates, displacements):
        # The saved theta_base is kept as saved, in case the next step's base steps a stored one.
        self.base = torch.empty_like(self.theta)
        self.base_views = self._views(self.base)
        for views, saved in (
            (self.ref_views, references),
            (self.base_views, base_iterates),
            (self.delta_views, displacements),
        ):
            for view, tensor in zip(views, saved):
                view.copy_(tensor)
        self._versions = [p._version for p in self.params]

    def _views(self, flat):
        views, offset = [None] * len(self.params), 0
        for i in self._layout:
            p = self.params[i]
            views[i] = flat[offset : offset + p.numel()].view_as(p)
            offset += p.numel()
        return views

    def inner_product(self, grads):
        """<g, delta> over this block's parameters that have a gradient, as a 0-d tensor (None if
        none has): one dot over the gathered small gradients and one per large tensor."""
        if all(g is not None for g in grads):
            dots = [torch.dot(grads[i].reshape(-1), self.flat_deltas[i]) for i in self.large]
            if self.small:
                torch.cat([grads[i].reshape(-1) for i in self.small], out=self.gathered_grads)
                dots.append(torch.dot(self.gathered_grads, self.small_delta))
        else:
            dots = [torch.dot(g.reshape(-1), d) for g, d in zip(grads, self.flat_deltas) if g is not None]
        if not dots:
            return None
        return dots[0] if len(dots) == 1 else torch.stack(dots).sum()


def _inner_product(blocks, grads):
    """h = sum over blocks of <g, delta>, with one device-to-host transfer per device; None if a
    gradient is not finite."""
    sums_by_device = {}
    for block, block_grads in zip(blocks, grads):
        block_sum = block.inner_product(block_grads)
        if block_sum is not None:
            sums_by_device.setdefault(block.theta.device, []).append(block_sum)
    # Blocks of one device (several dtypes) add up on it, in float64, before the one transfer.
    h = 0.0
    for sums in sums_by_device.values():
        h += float(sums[0] if len(sums) == 1 else torch.stack([s.double() for s in sums]).sum())
    if math.isfinite(h):
        return h
    pairs = [
        (g.reshape(-1), d)
        for block, block_grads in zip(blocks, grads)
        for g, d in zip(block_grads, block.flat_deltas)
        if g is not None
    ]
    if not all(torch.isfinite(g).all() for g, _ in pairs):
        return None
    # A float32 overflow of finite inputs; float64 holds any product of two float32s. (float64
    # parameters can overflow even there: the tuners clip an infinite h, and inf - inf points nowhere.)
    h = sum(float(torch.dot(g.double(), d.double())) for g, d in pairs)
    return 0.0 if math.isnan(h) else h
