"""The bf16 learner: a JNN gradient step in bf16 arithmetic on fp32 master weights, with as few
passes over the weights as the step needs.

Model-1's JNN holds 8.8 M parameters, 98 % of them in dense1 (33,732 x 256); its step on a CPU
is bound by memory traffic over those weights, not by arithmetic. Under plain autocast a step
cast the online and the target weights to bf16 (twice 35 MB read, 17 MB written), the bf16
gradient back to fp32, then ran Adam (seven passes of 35 MB) and the target's soft update
(three more) as separate kernels: on the 2-core dev CPU about 60 % of the step. Here:

- The master weights (the agent's ``q`` and ``target`` networks, fp32), Adam's two moments
  and the bf16 copies live in flat buffers, one slot per parameter. The bf16 copies are the
  parameters of two shadow networks that the step's forward and backward passes run on.
- One fused kernel (``torch.compile``; the same function eager where no compiler works) reads
  the bf16 gradient, the master weights, the moments and the target once and writes the
  updated weights, moments, target and both bf16 copies: Adam (torch's formula, the moments
  and the weights fp32), then ``target <- target + tau (weights - target)``.
- dense1's gradient is written by one GEMM, g^T x, straight into its slot, from the rows that
  carry gradient only (the next-state rows share the forward GEMM and are left out of it).
  (Storing that weight transposed would make this GEMM 1.7 ms faster on the dev CPU, but a
  (out, in) view of it gives other fp32 forward results than the contiguous weight, and the
  update kernel reading a transposed gradient ran 5x slower.)

The agent's ``q``, ``target`` and ``optimizer`` stay the objects checkpoints save and load: the
parameters are views of the master buffer and Adam's state tensors views of the moment buffers,
so a checkpoint written on this path loads on the fp32 path and back (``repack`` after a load).
What differs from the fp32 reference: the forward and backward arithmetic is bf16 (the weights
and activations rounded to 8 bits of mantissa, sums in fp32 inside the GEMMs), and DQfD's L2
term enters as its exact gradient ``2 lambda theta`` of the fp32 weights.
"""

from __future__ import annotations

import copy
import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch.nn import functional as F

from agents.networks import JNN

log = logging.getLogger(__name__)

BF16 = torch.bfloat16


def adam_target_update(
    weights: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
    target: torch.Tensor, grad16: torch.Tensor, weights16: torch.Tensor,
    target16: torch.Tensor, lr: torch.Tensor, beta1: torch.Tensor, beta2: torch.Tensor,
    eps: torch.Tensor, bias_correction1: torch.Tensor, bias_correction2_sqrt: torch.Tensor,
    tau: torch.Tensor, grad_scale: torch.Tensor, l2_grad: torch.Tensor,
) -> None:
    """One Adam step and the target's soft update over flat slices, in place.

    grad = grad16 * grad_scale + l2_grad * weights (the clipping factor and DQfD's L2
    gradient; 1 and 0 without them); then torch's Adam: m <- lerp(m, grad, 1 - beta1),
    v <- beta2 v + (1 - beta2) grad^2, w <- w - lr / bc1 * m / (sqrt(v) / sqrt(bc2) + eps);
    target <- target + tau (w - target); the bf16 copies of w and target. The scalars are
    0-d tensors so that the compiled kernel is not rebuilt as the bias corrections change."""
    g = grad16.float() * grad_scale + l2_grad * weights
    m = torch.lerp(exp_avg, g, 1.0 - beta1)
    v = exp_avg_sq * beta2 + g * g * (1.0 - beta2)
    w = weights - (lr / bias_correction1) * m / (v.sqrt() / bias_correction2_sqrt + eps)
    t = torch.lerp(target, w, tau)  # exact at tau 0 and 1 (the hard update), as lerp_ is
    exp_avg.copy_(m)
    exp_avg_sq.copy_(v)
    weights.copy_(w)
    target.copy_(t)
    weights16.copy_(w)
    target16.copy_(t)


_kernel: dict[str, Callable[..., None]] = {}


def _update_kernel() -> Callable[..., None]:
    """``adam_target_update`` compiled once per process (symbolic length), or eager where
    compiling fails (then logged once)."""
    if "fn" not in _kernel:
        _kernel["fn"] = torch.compile(adam_target_update, dynamic=True, fullgraph=True)
    return _kernel["fn"]


def _run_kernel(*args: torch.Tensor) -> None:
    fn = _update_kernel()
    try:
        fn(*args)
    except Exception as exc:  # no C++ compiler, or an inductor failure: same maths, eager
        if fn is adam_target_update:
            raise
        log.warning("compiled bf16 update unavailable (%s); running it eager (slower)",
                    type(exc).__name__)
        _kernel["fn"] = adam_target_update
        adam_target_update(*args)


class Dense1Rows(torch.autograd.Function):
    """dense1 over gradient rows and gradient-free rows in one forward GEMM; the backward
    writes the weight's gradient (transposed, x^T g) and the bias' into the learner's slots
    and returns only the input's gradient."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, rest: torch.Tensor | None, weight: torch.Tensor,
                bias: torch.Tensor, grad_weight: torch.Tensor, grad_bias: torch.Tensor
                ) -> torch.Tensor:
        rows = x if rest is None else torch.cat((x, rest))
        ctx.save_for_backward(x, weight)
        ctx.sinks = (grad_weight, grad_bias)
        return F.linear(rows, weight, bias)

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, weight = ctx.saved_tensors
        g = grads[0][: x.shape[0]]
        grad_weight, grad_bias = ctx.sinks
        if ctx.needs_input_grad[2]:
            torch.mm(g.t(), x, out=grad_weight)
            grad_bias.copy_(g.sum(0))
        grad_x = g.mm(weight) if ctx.needs_input_grad[0] else None
        return grad_x, None, None, None, None, None


class _Conv1ReLU(torch.autograd.Function):
    """ReLU(patches W^T + b) in one oneDNN call (no bias broadcast, no separate ReLU pass);
    the patches (cut from the uint8 image) carry no gradient."""

    @staticmethod
    def forward(ctx: Any, patches: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
                ) -> torch.Tensor:
        y = torch.ops.mkldnn._linear_pointwise(patches, weight, bias, "relu", [None], "")
        ctx.save_for_backward(patches, y)
        return y

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        patches, y = ctx.saved_tensors
        gy = torch.ops.aten.threshold_backward(grads[0], y, 0)
        return None, gy.t().mm(patches), gy.sum(0)


class _Conv2ReLURows(torch.autograd.Function):
    """dense1's input rows from conv2's input: [ReLU(conv2(x)) flattened in (C, H, W) order |
    scalars], conv2 (3x3, stride 2, 'valid') and its ReLU one oneDNN call, whose NHWC output is
    copied once into the rows (no contiguous NCHW tensor and concatenation after it). The
    scalars carry no gradient."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                scalars: torch.Tensor) -> torch.Tensor:
        out = torch.ops.mkldnn._convolution_pointwise(
            x, weight, bias, [0, 0], [2, 2], [1, 1], 1, "relu", [None], "")
        b, c, h, w = out.shape
        n = c * h * w
        rows = out.new_empty(b, n + scalars.shape[1])
        rows[:, :n].view(b, c, h, w).copy_(out)
        rows[:, n:].copy_(scalars)
        ctx.save_for_backward(x, weight, out)
        return rows

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, weight, out = ctx.saved_tensors
        b, c, h, w = out.shape
        # the NCHW view of the rows' gradient made NHWC first: threshold_backward straight
        # from the strided view ran 9x slower on the dev CPU
        g = grads[0][:, : c * h * w].view(b, c, h, w).contiguous(memory_format=torch.channels_last)
        g = torch.ops.aten.threshold_backward(g, out, 0)
        gx, gw, gb = torch.ops.aten.convolution_backward(
            g, x, weight, [weight.shape[0]], [2, 2], [0, 0], [1, 1], False, [0, 0], 1,
            list(ctx.needs_input_grad[:3]))
        return gx, gw, gb, None


@functools.cache
def fused_kernels(dtype: torch.dtype = BF16) -> bool:
    """Whether oneDNN's fused GEMM + ReLU and convolution + ReLU kernels run on this CPU in
    ``dtype``: tried once on tiny tensors. oneDNN builds the bf16 ones only where the CPU has
    bf16 conversions (AVX512-BW or AVX-NE-CONVERT); an AMD EPYC with AVX2 alone has neither,
    and there ``dense_rows`` in bf16 runs the unfused ``features_patches`` (the same result to
    the bit). The fp32 ones run wherever oneDNN does."""
    if not torch.backends.mkldnn.is_available():
        return False
    a = torch.ones(2, 16, dtype=dtype)
    x = torch.ones(1, 2, 5, 5, dtype=dtype).contiguous(memory_format=torch.channels_last)
    try:
        torch.ops.mkldnn._linear_pointwise(a, torch.ones(3, 16, dtype=dtype),
                                           torch.zeros(3, dtype=dtype), "relu", [None], "")
        torch.ops.mkldnn._convolution_pointwise(
            x, torch.ones(3, 2, 3, 3, dtype=dtype), None, [0, 0], [2, 2], [1, 1], 1, "relu",
            [None], "")
    except RuntimeError:
        return False
    return True


def dense_rows(net: JNN, scalars: torch.Tensor,
               patches: tuple[torch.Tensor, tuple[int, int, int]]) -> torch.Tensor:
    """dense1's input rows ``JNN.dense_input(net.features_patches(image), scalars)`` (the same
    arithmetic to the bit) in the network's dtype (bf16 on the shadow networks, fp32 on the
    fp32 learner), from the image's conv1 patches (``conv1_patches(image, dtype)``: cut once,
    shared by networks reading the same images). Where this CPU has them (``fused_kernels``)
    each convolution and its ReLU is one oneDNN kernel and conv2's output goes straight into
    the rows: on the dev CPU this removed the bias broadcast and the two ReLU passes (a tenth
    of the bf16 step), then a copy and a concatenation per image set."""
    rows, (b, h1, w1) = patches
    if not fused_kernels(rows.dtype) or net.conv2.kernel_size != (3, 3) \
            or net.conv2.stride != (2, 2):
        return JNN.dense_input(net.features_from_patches(rows, (b, h1, w1)), scalars)
    y = _Conv1ReLU.apply(rows, net.conv1_matrix(), net.conv1.bias)
    return _Conv2ReLURows.apply(net.conv2_input(y, b, h1, w1), net.conv2.weight, net.conv2.bias,
                                scalars.to(y.dtype))


@dataclass(frozen=True)
class _Slot:
    """Where one parameter lives in the flat buffers."""

    name: str
    offset: int
    numel: int
    shape: tuple[int, ...]

    def view(self, flat: torch.Tensor) -> torch.Tensor:
        """The parameter's part of a flat buffer, in the parameter's shape."""
        return flat[self.offset: self.offset + self.numel].view(self.shape)


class Bf16Learner:
    """The buffers, shadow networks and update of the bf16 path for one agent's ``q``,
    ``target`` and Adam ``optimizer`` (module docstring). ``repack`` after anything replaces
    their tensors (a checkpoint load, a rebuilt optimizer)."""

    def __init__(self, q: JNN, target: JNN, optimizer: torch.optim.Adam) -> None:
        self.q, self.target = q, target
        self.slots: list[_Slot] = []
        offset = 0
        for name, p in q.named_parameters():
            self.slots.append(_Slot(name, offset, p.numel(), tuple(p.shape)))
            offset += p.numel()
        self.numel = offset
        self.weights = torch.empty(offset)
        self.target_weights = torch.empty(offset)
        self.exp_avg = torch.zeros(offset)
        self.exp_avg_sq = torch.zeros(offset)
        self.weights16 = torch.empty(offset, dtype=BF16)
        self.target16 = torch.empty(offset, dtype=BF16)
        self.grad16 = torch.zeros(offset, dtype=BF16)
        self.q16: JNN = copy.deepcopy(q)
        self.target16_net: JNN = copy.deepcopy(target)
        self.q16.requires_grad_(False)
        self.target16_net.requires_grad_(False)
        self._slot = {s.name: s for s in self.slots}
        self.optimizer = optimizer
        self.repack(optimizer)

    # ---------------------------------------------------------------- buffers
    def repack(self, optimizer: torch.optim.Adam | None = None) -> None:
        """Move ``q``'s and ``target``'s weights and the optimizer's Adam moments into the
        flat buffers (values kept), point the parameters and the state at them, and refresh
        the bf16 copies; which parameters train follows ``requires_grad`` on ``q``."""
        if optimizer is not None:
            self.optimizer = optimizer
        params = dict(self.q.named_parameters())
        targets = dict(self.target.named_parameters())
        shadows = dict(self.q16.named_parameters())
        target_shadows = dict(self.target16_net.named_parameters())
        self.exp_avg.zero_()
        self.exp_avg_sq.zero_()
        step = 0.0
        for s in self.slots:
            p, t = params[s.name], targets[s.name]
            view = s.view(self.weights)
            if p.data.data_ptr() != view.data_ptr():
                view.copy_(p.detach())
                p.data = view
            tview = s.view(self.target_weights)
            if t.data.data_ptr() != tview.data_ptr():
                tview.copy_(t.detach())
                t.data = tview
            state = self.optimizer.state.get(p)
            if state and "exp_avg" in state:
                s.view(self.exp_avg).copy_(state["exp_avg"])
                s.view(self.exp_avg_sq).copy_(state["exp_avg_sq"])
                step = float(state["step"])
            shadows[s.name].data = s.view(self.weights16)
            target_shadows[s.name].data = s.view(self.target16)
        self.trainable = [s for s in self.slots if params[s.name].requires_grad]
        self.q16.requires_grad_(False)  # a layer frozen since the last repack needs no grad
        for s in self.trainable:
            p = params[s.name]
            self.optimizer.state[p] = {
                "step": torch.tensor(step, dtype=torch.float32),
                "exp_avg": s.view(self.exp_avg), "exp_avg_sq": s.view(self.exp_avg_sq),
            }
            shadows[s.name].requires_grad_(s.name not in ("dense1.bias",))
        self.step = step
        self.ranges = _runs(self.trainable)
        self.weights16.copy_(self.weights)
        self.target16.copy_(self.target_weights)

    # ------------------------------------------------------------ forward pass
    def dense1_grad_sinks(self) -> tuple[torch.Tensor, torch.Tensor]:
        """dense1's weight and bias slots of the flat gradient, where ``Dense1Rows`` on the
        online shadow writes their gradient."""
        w, b = self._slot["dense1.weight"], self._slot["dense1.bias"]
        return w.view(self.grad16), b.view(self.grad16)

    # ------------------------------------------------------------------ update
    def zero_grad(self) -> None:
        """Drop the shadow's autograd gradients before a backward pass."""
        for p in self.q16.parameters():
            p.grad = None

    def collect_grads(self) -> None:
        """Copy the autograd gradients of the small layers into the flat gradient (dense1's
        arrive there directly)."""
        shadows = dict(self.q16.named_parameters())
        for s in self.trainable:
            g = shadows[s.name].grad
            if g is not None:
                s.view(self.grad16).copy_(g)
            elif not s.name.startswith("dense1."):
                s.view(self.grad16).zero_()

    def gradient(self, name: str) -> torch.Tensor:
        """The last step's gradient of parameter ``name`` (bf16, the parameter's shape)."""
        return self._slot[name].view(self.grad16)

    def l2_sum(self) -> torch.Tensor:
        """Sum of squares of the trainable fp32 weights."""
        return sum((self.weights[a:b].square().sum() for a, b in self.ranges), torch.zeros(()))

    def apply(self, tau: float, l2_grad: float = 0.0, clip_norm: float | None = None) -> None:
        """The Adam step on the collected gradient (plus ``l2_grad`` times the weights,
        clipped to global norm ``clip_norm``), then ``target += tau (weights - target)``."""
        group = self.optimizer.param_groups[0]
        beta1, beta2 = group["betas"]
        if group.get("weight_decay", 0.0) or group.get("amsgrad") or group.get("maximize"):
            raise ValueError("the bf16 learner runs plain Adam (no weight decay, amsgrad)")
        self.step += 1.0
        scale = 1.0
        if clip_norm is not None:
            sq = sum(((self.grad16[a:b].float() + l2_grad * self.weights[a:b]).square().sum()
                      for a, b in self.ranges), torch.zeros(()))
            norm = float(sq.sqrt())
            scale = min(1.0, clip_norm / (norm + 1e-6))  # torch's clip_grad_norm_ factor
        scalars = [torch.tensor(float(x), dtype=torch.float32) for x in (
            group["lr"], beta1, beta2, group["eps"], 1.0 - beta1 ** self.step,
            (1.0 - beta2 ** self.step) ** 0.5, tau, scale, l2_grad)]
        for a, b in self.ranges:
            _run_kernel(self.weights[a:b], self.exp_avg[a:b], self.exp_avg_sq[a:b],
                        self.target_weights[a:b], self.grad16[a:b], self.weights16[a:b],
                        self.target16[a:b], *scalars)
        if tau:  # frozen layers' targets follow their fixed weights, as on the fp32 path
            for s in self.slots:
                if s not in self.trainable:
                    t = s.view(self.target_weights)
                    t.lerp_(s.view(self.weights), tau)
                    s.view(self.target16).copy_(t)
        params = dict(self.q.named_parameters())
        for s in self.trainable:
            self.optimizer.state[params[s.name]]["step"].fill_(self.step)


def _runs(slots: list[_Slot]) -> list[tuple[int, int]]:
    """Contiguous [start, end) ranges covering ``slots`` (in buffer order)."""
    out: list[tuple[int, int]] = []
    for s in slots:
        if out and out[-1][1] == s.offset:
            out[-1] = (out[-1][0], s.offset + s.numel)
        else:
            out.append((s.offset, s.offset + s.numel))
    return out
