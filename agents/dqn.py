"""DQN, Double DQN and DQfD learners over the JNN, for any env with the project's spaces.

The agent only sees gymnasium spaces and observation dicts (``image``, ``scalars``); it knows
nothing of the simulator.

Targets (1-step, or n-step with the batch's ``rewards_n``/``discounts_n``):
  DQN:  y = r + discount * max_a Q_target(s', a)
  DDQN: y = r + discount * Q_target(s', argmax_a Q_online(s', a))
where ``discount = gamma^k (1 - terminated)`` comes with the batch (the memory's gamma, the one
place the discount factor is set). Loss: Huber(Q(s, a) - y) weighted by the
importance weights. DQfD (Hester et al. 2018, thesis Eq. II.47) adds lambda_n times the n-step
TD loss, lambda_e times the large-margin loss ``max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)`` on
demonstration rows (l = margin where a != a_E, else 0) and lambda_l2 times the squared norm of
the trainable parameters. Target network: soft update ``theta' <- tau theta + (1 - tau) theta'``
after each gradient step when ``target_update < 1`` (keras-rl's convention), else a hard copy
every ``int(target_update)`` gradient steps.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import platform
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from agents.mixed_precision import BF16, Bf16Learner, Dense1Rows, dense_rows
from agents.networks import JNN, NetworkConfig, build_jnn, count_parameters
from agents.replay import Batch, ReplayBuffer

Precision = Literal["auto", "fp32", "bf16"]
MIN_BF16_GEMM_ROWS = 33
"""Rows the bf16 dense pass is padded to at least: on the dev CPU (oneDNN, AMX) a bf16 GEMM of
32 x 33,732 by 33,732 x 256 took 7.5-11 ms and the same with 33 or more rows 2.5 ms."""


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_MMAP_MAX = -1, -3, -4  # glibc mallopt parameters
_GLIBC_MMAP_MAX = 65536  # glibc's default M_MMAP_MAX
_heap_state: dict[str, Any] = {}


@contextlib.contextmanager
def reuse_heap() -> Iterator[None]:
    """Serve every allocation from glibc's heap inside the block (no fresh mmap).

    A learning step allocates tensors of the dense1 weight's size (the fp32 gradient, 34 MB
    for Model-1) above glibc's largest mmap threshold (32 MB): each is a fresh mapping whose
    pages fault in on first touch (on the dev VM 12-15 ms per 34 MB, more than the arithmetic).
    Inside the block they come from the heap and are reused step after step; outside it the
    mmap threshold is 32 MB and up to 256 MB of free heap is kept. No-op without glibc.
    """
    if "libc" not in _heap_state:
        libc = None
        if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
            with contextlib.suppress(OSError, AttributeError):
                libc = ctypes.CDLL("libc.so.6")
                libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20)
                libc.mallopt(_M_TRIM_THRESHOLD, 256 << 20)
        _heap_state["libc"] = libc
    libc = _heap_state["libc"]
    if libc is None:
        yield
        return
    libc.mallopt(_M_MMAP_MAX, 0)
    try:
        yield
    finally:
        libc.mallopt(_M_MMAP_MAX, _GLIBC_MMAP_MAX)


def bf16_supported() -> bool:
    """Whether this CPU has native bf16 arithmetic (AVX512-BF16 or AMX tiles) for oneDNN."""
    cpu = getattr(torch, "cpu", None)
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)


AUTO_BF16_MIN_PARAMETERS = 1_000_000
"""'auto' picks bf16 from this network size on: on the 2-core dev CPU a step of the 0.2 M and
0.74 M parameter JNNs (20x20, 30x100 images) gained 10-17 % in bf16, within the machine's noise
and not worth the rounding; the 2.1 M one 26 %, Model-1 (8.8 M) ~1.6x (``bench --learner``)."""


def resolve_precision(
    precision: str, n_parameters: int | None = None
) -> Literal["fp32", "bf16"]:
    """The arithmetic a ``precision`` setting runs: 'auto' is bf16 where ``bf16_supported``
    and the network has at least ``AUTO_BF16_MIN_PARAMETERS`` (when given), else fp32; 'bf16'
    on a CPU without bf16 is an error (it would be emulated, slower than fp32)."""
    if precision == "fp32":
        return "fp32"
    if precision == "auto":
        if n_parameters is not None and n_parameters < AUTO_BF16_MIN_PARAMETERS:
            return "fp32"
        return "bf16" if bf16_supported() else "fp32"
    if precision == "bf16":
        if not bf16_supported():
            raise ValueError("precision 'bf16' needs a CPU with AVX512-BF16 or AMX; "
                             "use 'auto' or 'fp32'")
        return "bf16"
    raise ValueError(f"unknown precision {precision!r} (auto, fp32, bf16)")


@dataclass(frozen=True)
class EpsilonSchedule:
    """Linear annealed epsilon-greedy with warm-up (SPEC.md Table C-1)."""

    start: float = 1.0
    """Epsilon at step 0 (Table C-1: 1.0)."""
    end: float = 0.1
    """Epsilon after annealing (Table C-1: 0.1)."""
    anneal_steps: int = 15_000
    """Steps from ``start`` to ``end``, counted from step 0 as keras-rl does (Table C-1: 15,000)."""
    warmup_steps: int = 180
    """Uniformly random steps before learning begins (Table C-1: 180)."""

    def value(self, step: int) -> float:
        """Epsilon at environment step ``step`` (1.0 during warm-up)."""
        if step < self.warmup_steps:
            return 1.0
        if self.anneal_steps <= 0:
            return self.end
        frac = min(1.0, step / self.anneal_steps)
        return self.start + frac * (self.end - self.start)


@dataclass(frozen=True)
class DQNConfig:
    """Learner settings; defaults from SPEC.md Table C-1 (DDQN, Adam 0.00025, tau 0.001)."""

    double: bool = True
    """Double DQN target (online net picks, target net evaluates) instead of DQN's max."""
    lr: float = 0.00025
    """Adam learning rate (Table C-1: 0.00025)."""
    batch_size: int = 32
    """Mini-batch size (ours: keras-rl's default 32)."""
    target_update: float = 0.001
    """< 1: soft update factor tau per gradient step (Table C-1: 0.001); >= 1: hard copy period."""
    huber_delta: float = 1.0
    """Huber loss threshold (ours: 1.0)."""
    n_step_td: bool = False
    """Plain TD loss on the batch's n-step fields instead of the 1-step ones."""
    dqfd: bool = False
    """Add the DQfD losses: n-step TD, large margin on demonstration rows, L2."""
    lambda_n: float = 1.0
    """Weight of the n-step TD loss in DQfD (Hester et al.: 1.0)."""
    lambda_e: float = 1.0
    """Weight of the large-margin imitation loss (Table C-1 Lam_2: 1)."""
    lambda_l2: float = 1e-5
    """Weight of the L2 loss on trainable parameters (Hester et al.: 1e-5)."""
    large_margin: float = 0.8
    """Margin l(a_E, a) for a != a_E (Table C-1: 0.8)."""
    grad_clip_norm: float | None = None
    """Clip the gradient's global norm to this value (None: no clipping, as keras-rl)."""
    frozen_layers: tuple[str, ...] = ()
    """JNN layers kept fixed (transfer learning; the thesis froze 'head')."""
    precision: Precision = "auto"
    """Learner arithmetic: 'fp32', 'bf16' (bf16 forward and backward on fp32
    master weights, Adam and target; agents/mixed_precision.py) or
    'auto' (bf16 where the CPU has AVX512-BF16/AMX and the JNN has >= 1 M parameters, else
    fp32). Acting is fp32 on every path; checkpoints are the same on both."""
    reference: bool = False
    """Learn with the plain fp32 step: the JNN's modules as written (conv1 by oneDNN's
    1-channel convolution, a forward per network, autograd's fresh gradient tensors), glibc's
    default heap. What ``bench --learner`` measures the default against; needs ``precision``
    'fp32' or 'auto' (then fp32). Otherwise the fp32 step runs the bf16 path's passes in fp32
    (``_forward_fused``): conv1 as one GEMM over the images' 4x4 patches, its output
    channels-last into conv2 (whose backward oneDNN runs 2-3x faster so), each convolution with
    its ReLU one kernel, the next states' patches cut once for both networks, the online dense1
    one GEMM over the current and next-state rows with its weight gradient into a kept buffer,
    and freed memory kept in the process (``reuse_heap``): the same function, other rounding."""


def td_targets(
    rewards: torch.Tensor,
    discounts: torch.Tensor,
    next_q_online: torch.Tensor,
    next_q_target: torch.Tensor,
    double: bool,
) -> torch.Tensor:
    """r + discount * Q_target(s', a'), a' = argmax Q_online (double) or argmax Q_target."""
    if double:
        best = next_q_online.argmax(dim=1, keepdim=True)
        bootstrap = next_q_target.gather(1, best).squeeze(1)
    else:
        bootstrap = next_q_target.max(dim=1).values
    return rewards + discounts * bootstrap


def large_margin_loss(q: torch.Tensor, expert_actions: torch.Tensor, margin: float) -> torch.Tensor:
    """Per-row max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E), l = margin off the expert action."""
    margins = torch.full_like(q, margin)
    margins.scatter_(1, expert_actions.view(-1, 1), 0.0)
    q_expert = q.gather(1, expert_actions.view(-1, 1)).squeeze(1)
    return (q + margins).max(dim=1).values - q_expert


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta_target <- tau * theta_source + (1 - tau) * theta_target."""
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.lerp_(s, tau)


@torch.no_grad()
def hard_update(target: nn.Module, source: nn.Module) -> None:
    """theta_target <- theta_source."""
    target.load_state_dict(source.state_dict())


def obs_to_tensors(
    obs: Mapping[str, np.ndarray], batched: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """(image, scalars) tensors from an observation dict; adds the batch axis when not batched."""
    image = torch.as_tensor(np.asarray(obs["image"]))
    scalars = torch.as_tensor(np.asarray(obs["scalars"], dtype=np.float32))
    if not batched:
        image, scalars = image.unsqueeze(0), scalars.unsqueeze(0)
    return image, scalars


@dataclass(frozen=True)
class TrainStats:
    """What one gradient step did."""

    loss: float
    """Total loss."""
    td_loss: float
    """Weighted mean Huber TD loss (1-step, or n-step with n_step_td)."""
    n_step_loss: float
    """Weighted mean n-step Huber loss (DQfD; 0 otherwise)."""
    margin_loss: float
    """Weighted batch mean of the large-margin loss, 0 on agent rows (DQfD; 0 otherwise)."""
    l2_loss: float
    """Squared norm of the trainable parameters times lambda_l2 (DQfD; 0 otherwise)."""
    mean_q: float
    """Mean Q(s, a) of the batch."""
    td_errors: np.ndarray
    """|Q(s, a) - y| per row, for the priority update."""


class DQNAgent:
    """Online and target JNN, Adam, targets and losses; ``act`` for epsilon-greedy or greedy."""

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        network: NetworkConfig | None = None,
        config: DQNConfig | None = None,
        seed: int = 0,
    ) -> None:
        self.config = config or DQNConfig()
        self.network_config = network or NetworkConfig()
        torch.manual_seed(seed)
        self.q: JNN = build_jnn(observation_space, action_space, self.network_config)
        if self.config.reference and self.config.precision == "bf16":
            raise ValueError("the reference learner is fp32: precision 'bf16' with reference")
        self.precision = ("fp32" if self.config.reference else
                          resolve_precision(self.config.precision, count_parameters(self.q)))
        """The arithmetic the learner runs ('fp32' or 'bf16'), ``config.precision`` resolved."""
        self.target: JNN = copy.deepcopy(self.q)
        self.target.requires_grad_(False)
        self.n_actions = self.q.n_actions
        self.last_q_dtype: torch.dtype | None = None
        """dtype of Q(s, .) inside the last training step (bf16 on the bf16 path)."""
        self.gradient_steps = 0
        self.frozen: tuple[str, ...] = ()
        self.optimizer = self.make_optimizer()
        self._bf16 = (Bf16Learner(self.q, self.target, self.optimizer)
                      if self.precision == "bf16" else None)
        """The bf16 path's buffers and shadow networks (None on the fp32 path)."""
        self._dense1_grad: tuple[torch.Tensor, torch.Tensor] | None = None
        """The fused fp32 step's dense1 weight and bias gradient, kept from step to step."""
        if self.config.frozen_layers:
            self.freeze(self.config.frozen_layers)

    def make_optimizer(self) -> torch.optim.Adam:
        """Adam over the trainable parameters only.

        fused: one kernel per step; on the 2-core dev CPU a step over 4.3 M parameters took
        6.5 ms fused against 31 ms with the default per-tensor loop.
        """
        params = [p for p in self.q.parameters() if p.requires_grad]
        return torch.optim.Adam(params, lr=self.config.lr, fused=True)

    def freeze(self, layers: tuple[str, ...] | list[str]) -> None:
        """Fix the parameters of ``layers`` (JNN layer names); rebuilds the optimizer."""
        for name in layers:
            self.q.layer(name).requires_grad_(False)
        self.frozen = tuple(dict.fromkeys((*self.frozen, *layers)))
        self.optimizer = self.make_optimizer()
        if self._bf16 is not None:
            self._bf16.repack(self.optimizer)

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def q_values(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Q-values (n_actions,) of one observation."""
        image, scalars = obs_to_tensors(obs, batched=False)
        return self.q(image, scalars)[0].numpy()

    def act(
        self,
        obs: Mapping[str, np.ndarray],
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> int:
        """Epsilon-greedy action (greedy when epsilon is 0; ties go to the lowest index)."""
        if epsilon > 0.0:
            if rng is None:
                raise ValueError("epsilon > 0 needs an rng")
            if rng.random() < epsilon:
                return int(rng.integers(self.n_actions))
        return int(np.argmax(self.q_values(obs)))

    # ---------------------------------------------------------------- learning
    def _bootstrap_q(
        self, images: list[np.ndarray], scalars: list[np.ndarray]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Online and target Q of several next-state sets in one forward pass each."""
        image = torch.as_tensor(np.concatenate(images) if len(images) > 1 else images[0])
        scal = torch.as_tensor(np.concatenate(scalars) if len(scalars) > 1 else scalars[0])
        with torch.no_grad():
            q_target = self.target(image, scal)
            q_online = self.q(image, scal) if self.config.double else q_target
        return q_online, q_target

    def _forward_fused(
        self, batch: Batch, images: list[np.ndarray], scalars: list[np.ndarray]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Q(s, .) (with grad), online and target Q of the next states, returned fp32, in the
        fused step's passes: on the bf16 shadow networks (agents/mixed_precision.py) on the
        bf16 path, on ``q`` and ``target`` themselves on the fp32 one.

        conv1 is one GEMM over the images' patches and each convolution with its ReLU one
        oneDNN kernel (``dense_rows``); the next states' patches are cut once for both
        networks; the online net's dense1 is one GEMM over the current and next-state rows,
        its weight's gradient from the current rows only, written into a sink kept from step
        to step (the bf16 flat gradient, or the fp32 buffer ``_attach_dense1_grads`` hands to
        Adam). In bf16 the GEMMs are padded to ``MIN_BF16_GEMM_ROWS``.
        """
        image = torch.as_tensor(np.concatenate(images) if len(images) > 1 else images[0])
        scal = torch.as_tensor(np.concatenate(scalars) if len(scalars) > 1 else scalars[0])
        cur_image, cur_scal = obs_to_tensors({"image": batch.image, "scalars": batch.scalars}, True)
        b, n = cur_image.shape[0], image.shape[0]
        mp = self._bf16
        if mp is not None:
            online, target, dtype, pad = mp.q16, mp.target16_net, BF16, MIN_BF16_GEMM_ROWS
            sinks = mp.dense1_grad_sinks()
        else:
            online, target, dtype, pad = self.q, self.target, torch.float32, 0
            if self._dense1_grad is None:
                self._dense1_grad = (torch.empty_like(self.q.dense1.weight),
                                     torch.empty_like(self.q.dense1.bias))
            sinks = self._dense1_grad
        x_cur = dense_rows(online, cur_scal, online.conv1_patches(cur_image, dtype))
        with torch.no_grad():
            patches = target.conv1_patches(image, dtype)  # the next states': both nets read them
            x_t = dense_rows(target, scal, patches)
            if n < pad:
                x_t = torch.cat((x_t, x_t.new_zeros(pad - n, x_t.shape[1])))
            q_target = target.q_from_dense1(target.dense1(x_t))[:n]
            if self.config.double:
                rest = dense_rows(online, scal, patches)
            elif b < pad:
                rest = x_cur.new_zeros(pad - b, x_cur.shape[1])
            else:
                rest = None
        rows = online.q_from_dense1(Dense1Rows.apply(
            x_cur, rest, online.dense1.weight, online.dense1.bias, *sinks))
        q_cur = rows[:b]
        q_online = rows[b: b + n].detach() if self.config.double else q_target
        self.last_q_dtype = q_cur.dtype
        return q_cur.float(), q_online.float(), q_target.float()

    def _attach_dense1_grads(self) -> None:
        """After a backward pass of the fused fp32 step: dense1's gradient, which the step
        wrote into its buffer, becomes the parameters' ``.grad`` (added to what autograd left
        there: DQfD's L2 term). Nothing on the reference step, which never makes the buffer."""
        if self._dense1_grad is None or not self.q.dense1.weight.requires_grad:
            return
        for p, g in zip((self.q.dense1.weight, self.q.dense1.bias), self._dense1_grad,
                        strict=True):
            if p.grad is None:
                p.grad = g
            elif p.grad is not g:
                p.grad.add_(g)

    def compute_loss(self, batch: Batch) -> tuple[torch.Tensor, TrainStats]:
        """Loss of a batch and its statistics (no optimizer step)."""
        cfg = self.config
        b = len(batch.actions)
        actions = torch.as_tensor(batch.actions, dtype=torch.int64)
        weights = torch.as_tensor(batch.weights, dtype=torch.float32)
        use_n = cfg.dqfd or cfg.n_step_td
        use_1 = cfg.dqfd or not cfg.n_step_td
        images, scalars = [], []
        if use_1:
            images.append(batch.next_image)
            scalars.append(batch.next_scalars)
        if use_n:
            images.append(batch.next_image_n)
            scalars.append(batch.next_scalars_n)
        if not cfg.reference:
            q_all, q_online_next, q_target_next = self._forward_fused(batch, images, scalars)
        else:
            q_online_next, q_target_next = self._bootstrap_q(images, scalars)
            q_all = self.q(*obs_to_tensors({"image": batch.image, "scalars": batch.scalars}, True))
            self.last_q_dtype = q_all.dtype
        q_sa = q_all.gather(1, actions.view(-1, 1)).squeeze(1)

        def target(part: int, rewards: np.ndarray, discounts: np.ndarray) -> torch.Tensor:
            sl = slice(part * b, (part + 1) * b)
            return td_targets(
                torch.as_tensor(rewards, dtype=torch.float32),
                torch.as_tensor(discounts, dtype=torch.float32),
                q_online_next[sl],
                q_target_next[sl],
                cfg.double,
            )

        if use_1:
            y = target(0, batch.rewards, batch.discounts)
        else:
            y = target(0, batch.rewards_n, batch.discounts_n)
        per_row = F.huber_loss(q_sa, y, reduction="none", delta=cfg.huber_delta)
        td_loss = (weights * per_row).mean()
        loss = td_loss
        n_loss = margin = l2 = torch.zeros(())
        if cfg.dqfd:
            y_n = target(1, batch.rewards_n, batch.discounts_n)
            n_rows = F.huber_loss(q_sa, y_n, reduction="none", delta=cfg.huber_delta)
            n_loss = (weights * n_rows).mean()
            demo = torch.as_tensor(batch.is_demo, dtype=torch.float32)
            margin_rows = large_margin_loss(q_all, actions, cfg.large_margin) * demo
            margin = (weights * margin_rows).mean()
            if self._bf16 is not None:  # its gradient 2 lambda theta enters in the update
                l2 = self._bf16.l2_sum()
            else:
                l2 = sum(
                    (p.pow(2).sum() for p in self.q.parameters() if p.requires_grad),
                    torch.zeros(()),
                )
            loss = td_loss + cfg.lambda_n * n_loss + cfg.lambda_e * margin + cfg.lambda_l2 * l2
        stats = TrainStats(
            loss=float(loss.detach()),
            td_loss=float(td_loss.detach()),
            n_step_loss=float(n_loss.detach()),
            margin_loss=float(margin.detach()),
            l2_loss=float(cfg.lambda_l2 * l2.detach()) if cfg.dqfd else 0.0,
            mean_q=float(q_sa.detach().mean()),
            td_errors=(q_sa.detach() - y).abs().numpy(),
        )
        return loss, stats

    def train_step(self, batch: Batch) -> TrainStats:
        """One Adam step on ``batch``, then the target-network update."""
        if self._bf16 is not None:
            return self._train_step_bf16(batch)
        loss, stats = self.compute_loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._attach_dense1_grads()
        if self.config.grad_clip_norm is not None:
            nn.utils.clip_grad_norm_(
                [p for p in self.q.parameters() if p.requires_grad], self.config.grad_clip_norm
            )
        self.optimizer.step()
        self.gradient_steps += 1
        self.update_target()
        return stats

    def _train_step_bf16(self, batch: Batch) -> TrainStats:
        """``train_step`` on the bf16 path: the backward pass on the shadow network, then one
        fused Adam and target update (agents/mixed_precision.py)."""
        mp = self._bf16
        assert mp is not None
        cfg = self.config
        mp.zero_grad()
        loss, stats = self.compute_loss(batch)
        loss.backward()
        mp.collect_grads()
        tu = cfg.target_update
        if tu < 1.0:
            tau = tu
        else:
            tau = 1.0 if (self.gradient_steps + 1) % int(tu) == 0 else 0.0
        mp.apply(tau, 2.0 * cfg.lambda_l2 if cfg.dqfd else 0.0, cfg.grad_clip_norm)
        self.gradient_steps += 1
        return stats

    def parameter_gradients(self) -> dict[str, torch.Tensor]:
        """The gradient of the loss last backpropagated, per ``q`` parameter, fp32 (on the
        bf16 path the collected bf16 gradient plus DQfD's L2 term, as the update uses it)."""
        if self._bf16 is None:
            self._attach_dense1_grads()
            return {name: p.grad for name, p in self.q.named_parameters() if p.grad is not None}
        self._bf16.collect_grads()
        l2 = 2.0 * self.config.lambda_l2 if self.config.dqfd else 0.0
        return {s.name: self._bf16.gradient(s.name).float() + l2 * p
                for s, p in zip(self._bf16.slots, self.q.parameters(), strict=True)
                if p.requires_grad}

    def update_target(self) -> None:
        """Soft update each step (target_update < 1) or hard copy every int(target_update)."""
        if self._bf16 is not None:
            raise RuntimeError("the bf16 learner updates its target inside train_step")
        tu = self.config.target_update
        if tu < 1.0:
            soft_update(self.target, self.q, tu)
        elif self.gradient_steps % int(tu) == 0:
            hard_update(self.target, self.q)

    def learn(self, memory: ReplayBuffer, rng: np.random.Generator, step: int) -> TrainStats:
        """Sample a batch, take a gradient step and refresh the sampled rows' priorities."""
        batch = memory.sample(self.config.batch_size, rng, step)
        with contextlib.nullcontext() if self.config.reference else reuse_heap():
            stats = self.train_step(batch)
        memory.update_priorities(batch.indices, stats.td_errors)
        return stats

    # ------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """Online, target and optimizer state plus counters."""
        return {
            "q": self.q.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "gradient_steps": self.gradient_steps,
            "frozen": list(self.frozen),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what ``state_dict`` returned, or a policy export (``target`` and
        ``optimizer`` None, weights possibly half precision): then the target network is a
        copy of the online one and the optimizer starts fresh."""
        q = policy_weights(state)
        self.q.load_state_dict(q)
        self.target.load_state_dict(state["target"] if state.get("target") is not None else q)
        frozen = tuple(str(name) for name in state.get("frozen", ()))
        if frozen:
            self.freeze(frozen)
        if state.get("optimizer") is not None:
            self.optimizer.load_state_dict(state["optimizer"])
        if self._bf16 is not None:
            self._bf16.repack(self.optimizer)
        self.gradient_steps = int(state["gradient_steps"])


def policy_weights(state: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The online network's fp32 weights of an agent state: a full one, or a policy export
    (half-precision layers, int8 rows with one scale per row)."""
    q = {k: v.float() if v.is_floating_point() else v for k, v in state["q"].items()}
    for k, w in (state.get("q_int8") or {}).items():  # int8 export: one scale per row
        q[k] = w.float() * state["q_scale"][k][:, None]
    return q


def pretrain(
    agent: DQNAgent, memory: ReplayBuffer, steps: int, rng: np.random.Generator
) -> list[TrainStats]:
    """DQfD pre-training: ``steps`` gradient steps on the memory (demonstrations) alone."""
    if len(memory) == 0:
        raise ValueError("pre-training needs demonstrations in the memory")
    return [agent.learn(memory, rng, 0) for _ in range(steps)]
