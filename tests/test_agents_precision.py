"""Learner precision (dqn.precision): the bf16 path against the fp32 reference, the CPU
capability fallback, checkpoints on either path, and ``bench --learner``'s JSON."""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import agents.dqn as dqn_module
from agents.dqn import DQNAgent, DQNConfig, bf16_supported, resolve_precision
from agents.mixed_precision import BF16, fused_kernels
from agents.networks import JNN, NetworkConfig, count_parameters
from agents.replay import Batch, ReplayConfig, make_replay
from agents.testing import torch_threads


@pytest.fixture
def bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    """The bf16 path on any CPU: native where it has AVX512-BF16 or AMX, emulated by torch
    elsewhere (slower; every conversion rounds the same), so that its logic is tested on every
    machine and not only on the ones with bf16 arithmetic."""
    if not bf16_supported():
        monkeypatch.setattr(dqn_module, "bf16_supported", lambda: True)


needs_bf16 = pytest.mark.usefixtures("bf16")


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    with torch_threads(1):
        yield


def _space(image_shape: tuple[int, ...], n_scalars: int = 2) -> gym.spaces.Dict:
    return gym.spaces.Dict({
        "image": gym.spaces.Box(0, 255, image_shape, np.uint8),
        "scalars": gym.spaces.Box(-10.0, 10.0, (n_scalars,), np.float32),
    })


def _batch(image_shape: tuple[int, ...], n: int = 16, seed: int = 0) -> Batch:
    """A random batch; next-state and n-step next-state images differ."""
    rng = np.random.default_rng(seed)

    def images() -> np.ndarray:
        return rng.integers(0, 256, (n, *image_shape), dtype=np.uint8)

    def scalars() -> np.ndarray:
        return rng.normal(size=(n, 2)).astype(np.float32)

    return Batch(
        indices=np.arange(n), image=images(), scalars=scalars(),
        actions=rng.integers(0, 4, n), rewards=rng.normal(size=n).astype(np.float32),
        next_image=images(), next_scalars=scalars(),
        discounts=np.where(rng.random(n) < 0.2, 0.0, 0.99).astype(np.float32),
        rewards_n=rng.normal(size=n).astype(np.float32), next_image_n=images(),
        next_scalars_n=scalars(), discounts_n=np.full(n, 0.99**3, np.float32),
        is_demo=rng.random(n) < 0.5, weights=rng.uniform(0.3, 1.0, n).astype(np.float32),
    )


def _pair(config: DQNConfig, image_shape: tuple[int, ...] = (36, 64),
          network: NetworkConfig | None = None) -> tuple[DQNAgent, DQNAgent]:
    """The fp32 reference and a bf16 agent with the same initial weights."""
    space, actions = _space(image_shape), gym.spaces.Discrete(4)
    ref = DQNAgent(space, actions, network,
                   DQNConfig(**{**config.__dict__, "precision": "fp32", "reference": True}))
    fast = DQNAgent(space, actions, network, DQNConfig(**{**config.__dict__, "precision": "bf16"}))
    fast.load_state_dict(ref.state_dict())
    return ref, fast


def test_resolve_precision_auto_and_explicit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dqn_module, "bf16_supported", lambda: True)
    assert resolve_precision("auto", 8_787_814) == "bf16"
    assert resolve_precision("auto", 218_982) == "fp32"  # below AUTO_BF16_MIN_PARAMETERS
    assert resolve_precision("auto") == "bf16"
    assert resolve_precision("bf16", 10) == "bf16"
    assert resolve_precision("fp32", 8_787_814) == "fp32"
    with pytest.raises(ValueError, match="unknown precision"):
        resolve_precision("fp16")


def test_cpu_without_bf16_falls_back_to_fp32(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dqn_module, "bf16_supported", lambda: False)
    assert resolve_precision("auto", 8_787_814) == "fp32"
    with pytest.raises(ValueError, match="AVX512-BF16 or AMX"):
        resolve_precision("bf16")
    space = _space((72, 128))  # 2.1 M parameters: bf16 under 'auto' where the CPU has it
    agent = DQNAgent(space, gym.spaces.Discrete(4), config=DQNConfig(precision="auto"))
    assert count_parameters(agent.q) >= dqn_module.AUTO_BF16_MIN_PARAMETERS
    assert agent.precision == "fp32"
    agent.train_step(_batch((72, 128), n=4))
    assert agent.last_q_dtype == torch.float32


@needs_bf16
def test_precision_option_is_honoured() -> None:
    ref, fast = _pair(DQNConfig())
    assert (ref.precision, fast.precision) == ("fp32", "bf16")
    batch = _batch((36, 64))
    ref.train_step(batch)
    fast.train_step(batch)
    assert ref.last_q_dtype == torch.float32
    assert fast.last_q_dtype == torch.bfloat16  # Q(s, .) inside the step
    # fp32 master weights, Adam state and target on the bf16 path too
    assert all(p.dtype == torch.float32 for p in fast.q.parameters())
    assert all(p.dtype == torch.float32 for p in fast.target.parameters())
    state = fast.optimizer.state_dict()["state"]
    assert all(s["exp_avg"].dtype == torch.float32 for s in state.values())
    space = _space((72, 128))
    assert DQNAgent(space, gym.spaces.Discrete(4)).precision == "bf16"  # default: 'auto'


@needs_bf16
@pytest.mark.parametrize("config", [
    DQNConfig(),
    DQNConfig(double=False),
    DQNConfig(n_step_td=True),
    DQNConfig(dqfd=True),
], ids=["ddqn", "dqn", "n_step", "dqfd"])
def test_bf16_loss_close_to_fp32_on_the_same_batch(config: DQNConfig) -> None:
    ref, fast = _pair(config, network=NetworkConfig(dueling=True))
    batch = _batch((36, 64))
    loss_ref, stats_ref = ref.compute_loss(batch)
    loss_fast, stats_fast = fast.compute_loss(batch)
    assert loss_fast.dtype == torch.float32
    assert loss_fast.item() == pytest.approx(loss_ref.item(), rel=2e-2, abs=1e-3)
    assert stats_fast.mean_q == pytest.approx(stats_ref.mean_q, rel=2e-2, abs=2e-3)
    np.testing.assert_allclose(stats_fast.td_errors, stats_ref.td_errors, rtol=2e-2, atol=5e-3)
    # every trainable weight gets a gradient, pointing where the fp32 one does
    loss_ref.backward()
    loss_fast.backward()
    grads_ref, grads_fast = ref.parameter_gradients(), fast.parameter_gradients()
    assert set(grads_ref) == set(grads_fast) == {name for name, _ in ref.q.named_parameters()}
    for name, g_ref in grads_ref.items():
        g_fast = grads_fast[name]
        assert g_fast.shape == g_ref.shape and g_fast.dtype == torch.float32
        cos = torch.nn.functional.cosine_similarity(g_ref.flatten(), g_fast.flatten(), dim=0)
        assert cos.item() > 0.99, name


@needs_bf16
def test_bf16_training_tracks_fp32_over_steps() -> None:
    """50 steps on the same uniformly sampled batches (prioritized sampling would follow each
    path's own TD errors): the two nets' Q-values stay close."""
    ref, fast = _pair(DQNConfig())
    start, _ = _pair(DQNConfig())  # the initial weights (seed 0), for how far Q moved
    mem_cfg = ReplayConfig(capacity=400, prioritized=False)
    memories, rngs = [], []
    for _ in range(2):
        mem = make_replay(mem_cfg, (36, 64), 2)
        rng = np.random.default_rng(3)
        for _ in range(300):
            img = rng.integers(0, 256, (36, 64), dtype=np.uint8)
            mem.add(img, rng.normal(size=2).astype(np.float32), int(rng.integers(4)),
                    float(rng.normal()), img, rng.normal(size=2).astype(np.float32),
                    bool(rng.random() < 0.1), False)
        memories.append(mem)
        rngs.append(np.random.default_rng(5))
    for _ in range(50):
        ref.learn(memories[0], rngs[0], 10)
        fast.learn(memories[1], rngs[1], 10)
    probe = _batch((36, 64), n=32, seed=9)
    probe_in = (torch.as_tensor(probe.image), torch.as_tensor(probe.scalars))
    with torch.no_grad():
        q_start = start.q(*probe_in)
        q_ref, q_fast = ref.q(*probe_in), fast.q(*probe_in)
    moved = (q_ref - q_start).norm().item()
    apart = (q_fast - q_ref).norm().item()
    assert apart < 0.2 * moved  # measured 0.16 apart of 1.53 moved (0.10)
    assert fast.gradient_steps == ref.gradient_steps == 50


@pytest.mark.parametrize("config", [
    DQNConfig(),
    DQNConfig(double=False),
    DQNConfig(n_step_td=True),
    DQNConfig(dqfd=True, grad_clip_norm=0.5),
    DQNConfig(frozen_layers=("conv1", "head")),
    DQNConfig(frozen_layers=("dense1",)),
], ids=["ddqn", "dqn", "n_step", "dqfd_clipped", "frozen_conv1_head", "frozen_dense1"])
@pytest.mark.parametrize("shape,layout", [
    ((36, 64), "channels_first"), ((30, 102), "thesis_keras"), ((2, 31, 100), "channels_first"),
])
def test_default_fp32_step_is_the_reference_step(config: DQNConfig, shape: tuple[int, ...],
                                                 layout: str) -> None:
    """The default fp32 learner (conv1 as a patch GEMM, the next states' patches shared, the
    process heap kept) computes the reference's loss, TD errors and gradients up to fp32
    rounding, and three steps leave the same weights, online and target."""
    space, actions = _space(shape), gym.spaces.Discrete(4)
    net = NetworkConfig(dueling=True, conv_layout=layout)  # type: ignore[arg-type]
    ref = DQNAgent(space, actions, net, dataclasses.replace(config, precision="fp32",
                                                            reference=True))
    fast = DQNAgent(space, actions, net, dataclasses.replace(config, precision="fp32"))
    fast.load_state_dict(ref.state_dict())
    assert ref.precision == fast.precision == "fp32"
    batches = [_batch(shape, seed=k) for k in range(3)]
    loss_ref, stats_ref = ref.compute_loss(batches[0])
    loss_fast, stats_fast = fast.compute_loss(batches[0])
    assert loss_fast.item() == pytest.approx(loss_ref.item(), rel=1e-5, abs=1e-7)
    np.testing.assert_allclose(stats_fast.td_errors, stats_ref.td_errors, rtol=1e-4, atol=1e-6)
    loss_ref.backward()
    loss_fast.backward()
    grads_ref, grads_fast = ref.parameter_gradients(), fast.parameter_gradients()
    trainable = {name for name, p in ref.q.named_parameters() if p.requires_grad}
    assert set(grads_ref) == set(grads_fast) == trainable
    assert len(trainable) < 12 if config.frozen_layers else len(trainable) == 12
    for name, g in grads_ref.items():
        scale = g.abs().max().item()
        np.testing.assert_allclose(grads_fast[name].numpy(), g.numpy(), rtol=0,
                                   atol=1e-4 * scale + 1e-9, err_msg=name)
    ref.optimizer.zero_grad(set_to_none=True)
    fast.optimizer.zero_grad(set_to_none=True)
    for b in batches:
        ref.train_step(b)
        fast.train_step(b)
    for net_ref, net_fast in ((ref.q, fast.q), (ref.target, fast.target)):
        for (name, a), b in zip(net_ref.named_parameters(), net_fast.parameters(), strict=True):
            np.testing.assert_allclose(b.detach().numpy(), a.detach().numpy(), rtol=1e-4,
                                       atol=1e-5, err_msg=name)
    moved = max((a - b).abs().max().item() for a, b in
                zip(ref.q.parameters(), DQNAgent(space, actions, net, dataclasses.replace(
                    config, precision="fp32", reference=True)).q.parameters(), strict=True))
    assert moved > 5e-4  # the steps moved the weights (3 Adam steps of lr 2.5e-4: 7.5e-4)


def test_the_reference_learner_is_fp32() -> None:
    space, actions = _space((36, 64)), gym.spaces.Discrete(4)
    assert DQNAgent(space, actions, config=DQNConfig(reference=True)).precision == "fp32"
    with pytest.raises(ValueError, match="reference learner is fp32"):
        DQNAgent(space, actions, config=DQNConfig(precision="bf16", reference=True))


@pytest.mark.parametrize("shape,layout", [
    ((144, 256), "channels_first"), ((30, 100), "thesis_keras"), ((2, 30, 101), "channels_first"),
    ((2, 31, 100), "channels_first"), ((30, 102), "channels_first"),
])
def test_patch_gemm_features_equal_conv_features(shape: tuple[int, ...], layout: str) -> None:
    torch.manual_seed(0)
    net = JNN(shape, 3, 4, NetworkConfig(conv_layout=layout))  # type: ignore[arg-type]
    image = torch.randint(0, 256, (3, *shape), dtype=torch.uint8)
    np.testing.assert_allclose(net.features_patches(image).detach().numpy(),
                               net.features(image).detach().numpy(), rtol=1e-5, atol=1e-5)


@needs_bf16
def test_checkpoints_load_on_either_path() -> None:
    ref, fast = _pair(DQNConfig())
    batch = _batch((36, 64))
    fast.train_step(batch)
    ref.train_step(batch)
    ref_from_fast = DQNAgent(_space((36, 64)), gym.spaces.Discrete(4),
                             config=DQNConfig(precision="fp32"))
    ref_from_fast.load_state_dict(fast.state_dict())
    fast_from_ref = DQNAgent(_space((36, 64)), gym.spaces.Discrete(4),
                             config=DQNConfig(precision="bf16"))
    fast_from_ref.load_state_dict(ref.state_dict())
    obs = {"image": batch.image[0], "scalars": batch.scalars[0]}
    np.testing.assert_array_equal(ref_from_fast.q_values(obs), fast.q_values(obs))
    np.testing.assert_array_equal(fast_from_ref.q_values(obs), ref.q_values(obs))
    for a, b in zip(ref_from_fast.target.parameters(), fast.target.parameters(), strict=True):
        assert torch.equal(a, b)


def test_reuse_heap_is_reentrant_and_harmless() -> None:
    with dqn_module.reuse_heap():
        with dqn_module.reuse_heap():
            x = torch.ones(9_000_000)
        assert float(x.sum()) == 9_000_000.0


def test_bench_learner_json_shape(monkeypatch: pytest.MonkeyPatch,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    import scenarios.bench as bench
    from scenarios.cli import main

    tiny = functools.partial(bench.bench_learner, image_shape=(20, 20), rows=40)
    monkeypatch.setattr(bench, "bench_learner", tiny)
    assert main(["bench", "--learner", "--json", "--learner-steps", "2", "--rounds", "2",
                 "--learner-processes", "2"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    learner = result["learner"]
    assert learner["processes"] == 2
    for path in ("reference", "default"):  # the median of the two pairs' rates
        assert len(learner[path]["per_process"]) == 2
        assert learner[path]["gradient_steps_per_s"] == pytest.approx(
            sum(learner[path]["per_process"]) / 2)
    assert len(learner["per_process_ratio"]) == 2
    assert set(learner) >= {"reference", "default", "ratio", "network"}
    assert learner["reference"]["precision"] == "fp32"
    assert (learner["reference"]["step"], learner["default"]["step"]) == ("reference", "fused")
    assert learner["default"]["precision"] in ("fp32", "bf16")
    for path in ("reference", "default"):
        assert learner[path]["gradient_steps_per_s"] > 0
    assert learner["ratio"] == pytest.approx(learner["default"]["gradient_steps_per_s"]
                                             / learner["reference"]["gradient_steps_per_s"])
    assert learner["network"]["image_shape"] == [20, 20]
    assert main(["bench", "--learner", "--learner-processes", "0"]) == 2
    assert "--learner-processes must be at least 1" in capsys.readouterr().err
    assert learner["network"]["batch_size"] == 32


def test_run_from_before_the_precision_option_resumes_in_fp32(tmp_path: Any) -> None:
    """A last checkpoint whose config has no dqn.precision (written before the option) resumes
    with the default config, in fp32 as it was trained."""
    from agents.checkpoint import CHECKPOINT_DIR, LAST, load_checkpoint, save_checkpoint
    from agents.testing import GridChaseEnv
    from agents.train import TrainConfig, train

    cfg = TrainConfig(scenario="grid", total_steps=120, seed=1, eval_interval=0,
                      eval_episodes=2, checkpoint_interval=60, progress=False,
                      dqn=DQNConfig(batch_size=8, precision="fp32"),
                      replay=ReplayConfig(capacity=300))
    out = tmp_path / "run"
    train(GridChaseEnv, dataclasses.replace(cfg, total_steps=80), out)
    last = out / CHECKPOINT_DIR / LAST
    payload = load_checkpoint(last)
    for key in ("requested", "config"):
        del payload[key]["dqn"]["precision"]
        del payload[key]["dqn"]["reference"]  # nor the later dqn.reference: its default
    save_checkpoint(last, payload)
    resumed = train(GridChaseEnv, dataclasses.replace(cfg, dqn=DQNConfig(batch_size=8)), out)
    assert resumed.steps == 120
    assert resumed.agent.config.precision == "fp32"
    assert resumed.agent.config.reference is False
    with pytest.raises(ValueError, match="another config"):  # a changed option still refuses
        train(GridChaseEnv, dataclasses.replace(
            cfg, total_steps=140, dqn=DQNConfig(batch_size=8, reference=True)), out)


# ------------------------------------------------------- the bf16 learner's buffers and update
def _bf16_learner(seed: int = 0, frozen: tuple[str, ...] = ()) -> tuple[Any, JNN, JNN]:
    """A Bf16Learner over a small JNN (built directly: runs on any CPU, bf16 emulated where
    the CPU lacks it) and fp32 copies of its initial online and target networks."""
    from agents.mixed_precision import Bf16Learner

    torch.manual_seed(seed)
    q = JNN((36, 64), 2, 4)
    target = JNN((36, 64), 2, 4)  # other weights than q: the soft update is visible
    for name in frozen:
        q.layer(name).requires_grad_(False)
    opt = torch.optim.Adam([p for p in q.parameters() if p.requires_grad], lr=1e-3)
    ref_q, ref_t = JNN((36, 64), 2, 4), JNN((36, 64), 2, 4)
    ref_q.load_state_dict(q.state_dict())
    ref_t.load_state_dict(target.state_dict())
    return Bf16Learner(q, target, opt), ref_q, ref_t


@pytest.mark.parametrize("clip,l2", [(None, 0.0), (0.05, 0.0), (None, 2e-3)],
                         ids=["plain", "clipped", "l2"])
def test_fused_update_is_torch_adam_then_the_soft_target_update(clip: float | None,
                                                                l2: float) -> None:
    """Three steps of the fused kernel against torch's Adam (fp32, the same bf16 gradient
    given as fp32, clip_grad_norm_ for the clipping, + l2 * w for DQfD's L2) and
    target.lerp_(online, tau)."""
    mp, ref_q, ref_t = _bf16_learner()
    ref_opt = torch.optim.Adam(ref_q.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(3):
        mp.grad16.copy_(torch.randn(mp.numel, generator=gen) * 0.01)
        for s, p in zip(mp.slots, ref_q.parameters(), strict=True):
            p.grad = s.view(mp.grad16).float() + l2 * p.detach()
        if clip is not None:
            torch.nn.utils.clip_grad_norm_(ref_q.parameters(), clip)
        ref_opt.step()
        with torch.no_grad():
            for t, p in zip(ref_t.parameters(), ref_q.parameters(), strict=True):
                t.lerp_(p, 0.01)
        mp.apply(0.01, l2, clip)
    for (name, p), r in zip(mp.q.named_parameters(), ref_q.parameters(), strict=True):
        torch.testing.assert_close(p.detach(), r.detach(), rtol=1e-5, atol=1e-7, msg=name)
        assert not torch.equal(p.detach(), _bf16_learner()[1].get_parameter(name)), name
    for t, r in zip(mp.target.parameters(), ref_t.parameters(), strict=True):
        torch.testing.assert_close(t.detach(), r.detach(), rtol=1e-5, atol=1e-7)
    # Adam's state where torch keeps it, and the bf16 copies are the rounded fp32 weights
    for p, r in zip(mp.q.parameters(), ref_q.parameters(), strict=True):
        state, ref_state = mp.optimizer.state[p], ref_opt.state[r]
        assert float(state["step"]) == float(ref_state["step"]) == 3.0
        torch.testing.assert_close(state["exp_avg_sq"], ref_state["exp_avg_sq"],
                                   rtol=1e-4, atol=1e-12)
    assert torch.equal(mp.weights16, mp.weights.to(torch.bfloat16))
    assert torch.equal(mp.target16, mp.target_weights.to(torch.bfloat16))
    for p16, p in zip(mp.q16.parameters(), mp.q.parameters(), strict=True):
        assert torch.equal(p16, p.detach().to(torch.bfloat16))


def test_fused_update_leaves_frozen_layers_and_eager_matches_compiled() -> None:
    from agents import mixed_precision

    mp, ref_q, _ = _bf16_learner(frozen=("conv1", "head"))
    eager, _, _ = _bf16_learner(frozen=("conv1", "head"))
    assert {s.name for s in mp.trainable} == {
        name for name, p in ref_q.named_parameters() if not name.startswith(("conv1", "head"))}
    gen = torch.Generator().manual_seed(2)
    grad = torch.randn(mp.numel, generator=gen).to(torch.bfloat16)
    mp.grad16.copy_(grad)
    eager.grad16.copy_(grad)
    mp.apply(0.01)
    compiled = mixed_precision._kernel.pop("fn")
    try:
        mixed_precision._kernel["fn"] = mixed_precision.adam_target_update
        eager.apply(0.01)
    finally:
        mixed_precision._kernel["fn"] = compiled
    assert not any(p.requires_grad for name, p in mp.q16.named_parameters()
                   if name.startswith(("conv1", "head")))  # no gradient computed for them
    eager_frozen, _, _ = _bf16_learner()  # a layer frozen later (agent.freeze): repacked
    eager_frozen.q.dense2.requires_grad_(False)
    eager_frozen.repack()
    assert not eager_frozen.q16.dense2.weight.requires_grad
    assert "dense2.weight" not in {s.name for s in eager_frozen.trainable}
    for (name, p), r in zip(mp.q.named_parameters(), ref_q.parameters(), strict=True):
        if name.startswith(("conv1", "head")):
            assert torch.equal(p.detach(), r.detach()), name  # frozen: not moved
        else:
            assert not torch.equal(p.detach(), r.detach()), name
    torch.testing.assert_close(mp.weights, eager.weights, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(mp.target_weights, eager.target_weights, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("dtype", [
    pytest.param(BF16, id="bf16", marks=pytest.mark.skipif(
        not fused_kernels(BF16), reason="oneDNN has no fused bf16 kernels on this CPU (no "
        "AVX512-BW / AVX-NE-CONVERT): dense_rows in bf16 is features_patches itself")),
    pytest.param(torch.float32, id="fp32"),
])
def test_fused_dense_rows_equal_the_patch_features_to_the_bit(dtype: torch.dtype) -> None:
    """dense1's input rows from the fused kernels (conv2's output copied straight into the
    rows, the patches cut once) equal ``dense_input(features_patches)``, values and the conv
    layers' gradients, on both conv layouts, in bf16 (the shadow networks) and fp32."""
    from agents.mixed_precision import dense_rows

    assert fused_kernels(torch.float32) == torch.backends.mkldnn.is_available()
    torch.manual_seed(0)
    for shape, layout in (((1, 144, 256), "channels_first"), ((30, 100), "thesis_keras")):
        net = JNN(shape, 3, 4, NetworkConfig(conv_layout=layout)).to(dtype)  # type: ignore[arg-type]
        image = torch.randint(0, 256, (5, *shape), dtype=torch.uint8)
        scalars = torch.randn(5, 3)
        a = JNN.dense_input(net.features_patches(image), scalars)
        b = dense_rows(net, scalars, net.conv1_patches(image, dtype))
        assert b.shape == (5, net.n_features + 3) and b.dtype == dtype
        assert torch.equal(a, b), layout
        weights = [net.conv1.weight, net.conv1.bias, net.conv2.weight, net.conv2.bias]
        ga = torch.autograd.grad(a.float().square().sum(), weights)
        gb = torch.autograd.grad(b.float().square().sum(), weights)
        for x, y in zip(ga, gb, strict=True):
            assert torch.equal(x, y), layout


def test_bf16_agent_resumes_from_its_checkpoint_to_the_bit() -> None:
    """A bf16 agent's state loaded into a fresh bf16 agent: the next steps are identical
    (weights, Adam moments and target all restored into the flat buffers)."""
    space, actions = _space((36, 64)), gym.spaces.Discrete(4)
    config = DQNConfig(precision="bf16")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dqn_module, "bf16_supported", lambda: True)  # emulated where absent
        a = DQNAgent(space, actions, config=config)
        for seed in range(3):
            a.train_step(_batch((36, 64), seed=seed))
        b = DQNAgent(space, actions, config=config, seed=7)
        b.load_state_dict(a.state_dict())
        for seed in range(3, 5):
            a.train_step(_batch((36, 64), seed=seed))
            b.train_step(_batch((36, 64), seed=seed))
    assert b.gradient_steps == a.gradient_steps == 5
    for x, y in zip(a.q.parameters(), b.q.parameters(), strict=True):
        assert torch.equal(x, y)
    for x, y in zip(a.target.parameters(), b.target.parameters(), strict=True):
        assert torch.equal(x, y)


def test_bf16_hard_target_update_copies_every_period() -> None:
    space, actions = _space((36, 64)), gym.spaces.Discrete(4)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dqn_module, "bf16_supported", lambda: True)
        agent = DQNAgent(space, actions, config=DQNConfig(precision="bf16", target_update=3))
        start = [t.detach().clone() for t in agent.target.parameters()]
        for seed in range(2):
            agent.train_step(_batch((36, 64), seed=seed))
        for t, s in zip(agent.target.parameters(), start, strict=True):
            assert torch.equal(t, s)  # between copies the target stands still
        agent.train_step(_batch((36, 64), seed=2))
    for t, p in zip(agent.target.parameters(), agent.q.parameters(), strict=True):
        assert torch.equal(t, p)
    with pytest.raises(RuntimeError, match="inside train_step"):
        agent.update_target()
