"""DQN/DDQN targets, DQfD losses, target updates, epsilon schedule, frozen layers."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch
from torch import nn

from agents.dqn import (
    DQNAgent,
    DQNConfig,
    EpsilonSchedule,
    hard_update,
    large_margin_loss,
    pretrain,
    soft_update,
    td_targets,
)
from agents.networks import NetworkConfig
from agents.replay import Batch, ReplayBuffer, ReplayConfig, Transitions
from agents.testing import GridChaseEnv, expert_action, torch_threads
from agents.train import evaluate

PLAIN = NetworkConfig(dueling=False)


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    with torch_threads(1):
        yield


def test_double_dqn_and_dqn_targets_by_hand() -> None:
    rewards = torch.tensor([1.0, 2.0])
    discounts = torch.tensor([0.9, 0.5])
    online = torch.tensor([[1.0, 5.0], [3.0, 0.0]])  # picks actions 1 and 0
    target = torch.tensor([[10.0, 20.0], [30.0, 40.0]])
    # DDQN: 1 + 0.9 * 20, 2 + 0.5 * 30; DQN: 1 + 0.9 * 20, 2 + 0.5 * 40
    assert td_targets(rewards, discounts, online, target, True).tolist() == [19.0, 17.0]
    assert td_targets(rewards, discounts, online, target, False).tolist() == [19.0, 22.0]
    # termination: discount 0 -> reward only
    assert td_targets(rewards, torch.zeros(2), online, target, True).tolist() == [1.0, 2.0]


def test_large_margin_loss_by_hand() -> None:
    q = torch.tensor([[1.0, 2.0, 0.5], [1.0, 2.0, 0.5], [1.0, 0.5, 0.9]])
    expert = torch.tensor([0, 1, 0])
    loss = large_margin_loss(q, expert, 0.8)
    # max(1, 2.8, 1.3) - 1 = 1.8; max(1.8, 2, 1.3) - 2 = 0; max(1, 1.3, 1.7) - 1 = 0.7
    assert loss.tolist() == pytest.approx([1.8, 0.0, 0.7])


def test_soft_update_arithmetic_and_hard_update() -> None:
    src, tgt = nn.Linear(2, 1), nn.Linear(2, 1)
    with torch.no_grad():
        src.weight.fill_(1.0)
        src.bias.fill_(-2.0)
        tgt.weight.fill_(0.0)
        tgt.bias.fill_(0.0)
    soft_update(tgt, src, 0.001)
    assert tgt.weight.flatten().tolist() == pytest.approx([0.001, 0.001])
    soft_update(tgt, src, 0.001)
    # 0.001 + 0.001 * (1 - 0.001)
    assert tgt.weight.flatten().tolist() == pytest.approx([0.001999, 0.001999])
    assert tgt.bias.item() == pytest.approx(-2.0 * 0.001999)
    hard_update(tgt, src)
    assert tgt.weight.tolist() == [[1.0, 1.0]] and tgt.bias.item() == -2.0


def test_epsilon_schedule_values() -> None:
    sched = EpsilonSchedule(start=1.0, end=0.1, anneal_steps=15_000, warmup_steps=180)
    values = [sched.value(s) for s in (0, 179, 180, 7500, 15_000, 50_000)]
    assert values == pytest.approx([1.0, 1.0, 1.0 - 0.9 * 180 / 15_000, 0.55, 0.1, 0.1])


def _memory(env: GridChaseEnv, n: int, seed: int = 0, expert: bool = False) -> ReplayBuffer:
    mem = ReplayBuffer(ReplayConfig(capacity=4 * n, prioritized=False, n_step=3), (20, 20), 2)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        a = expert_action(obs) if expert else int(rng.integers(4))
        nxt, r, te, tr, _ = env.step(a)
        mem.add(obs["image"], obs["scalars"], a, r, nxt["image"], nxt["scalars"], te, tr)
        obs = nxt if not (te or tr) else env.reset()[0]
    return mem


def _constant_q_agent(bias: list[float], config: DQNConfig) -> DQNAgent:
    """An agent whose Q(s, .) is ``bias`` in every state (head weights zeroed)."""
    env = GridChaseEnv()
    agent = DQNAgent(env.observation_space, env.action_space, PLAIN, config, seed=0)
    with torch.no_grad():
        agent.q.head.weight.zero_()
        agent.q.head.bias.copy_(torch.tensor(bias))
    hard_update(agent.target, agent.q)
    return agent


def _batch(**fields: np.ndarray) -> Batch:
    n = 2
    base = {
        "indices": np.arange(n),
        "image": np.zeros((n, 20, 20), np.uint8),
        "scalars": np.zeros((n, 2), np.float32),
        "next_image": np.zeros((n, 20, 20), np.uint8),
        "next_scalars": np.zeros((n, 2), np.float32),
        "next_image_n": np.zeros((n, 20, 20), np.uint8),
        "next_scalars_n": np.zeros((n, 2), np.float32),
        "actions": np.array([0, 1]),
        "rewards": np.array([0.0, 10.0], np.float32),
        "discounts": np.array([0.5, 0.0], np.float32),
        "rewards_n": np.array([1.0, 10.0], np.float32),
        "discounts_n": np.array([0.25, 0.0], np.float32),
        "is_demo": np.array([True, False]),
        "weights": np.array([1.0, 0.5], np.float32),
    }
    base.update(fields)
    return Batch(**base)


def test_huber_loss_weighted_by_importance_weights_by_hand() -> None:
    agent = _constant_q_agent([1.0, 3.0, -5.0, -5.0], DQNConfig(huber_delta=1.0))
    loss, stats = agent.compute_loss(_batch())
    # Q(s, a) = (1, 3); y = (0 + 0.5 * 3, 10) -> delta (-0.5, -7) -> Huber (0.125, 6.5)
    assert stats.td_errors == pytest.approx([0.5, 7.0])
    assert loss.item() == pytest.approx((1.0 * 0.125 + 0.5 * 6.5) / 2)
    assert stats.mean_q == pytest.approx(2.0)


def test_dqfd_loss_by_hand() -> None:
    cfg = DQNConfig(dqfd=True, lambda_n=1.0, lambda_e=1.0, lambda_l2=1e-5, large_margin=0.8)
    agent = _constant_q_agent([1.0, 3.0, -5.0, -5.0], cfg)
    loss, stats = agent.compute_loss(_batch())
    td = (0.125 + 0.5 * 6.5) / 2
    n_step = (0.5 * 0.75**2 + 0.5 * 6.5) / 2  # y_n = (1 + 0.25 * 3, 10)
    margin = (1.0 * (3.0 + 0.8 - 1.0) + 0.0) / 2  # only the demo row
    l2 = sum(float(p.detach().pow(2).sum()) for p in agent.q.parameters())
    assert stats.td_loss == pytest.approx(td)
    assert stats.n_step_loss == pytest.approx(n_step)
    assert stats.margin_loss == pytest.approx(margin)
    assert stats.l2_loss == pytest.approx(1e-5 * l2, rel=1e-5)
    assert loss.item() == pytest.approx(td + n_step + margin + 1e-5 * l2, rel=1e-6)


def test_frozen_layers_unchanged_after_training() -> None:
    env = GridChaseEnv()
    mem = _memory(env, 200)
    cfg = DQNConfig(lr=1e-3, frozen_layers=("head",))
    agent = DQNAgent(env.observation_space, env.action_space, PLAIN, cfg, seed=0)
    agent.freeze(("conv1",))
    before = {k: v.clone() for k, v in agent.q.state_dict().items()}
    rng = np.random.default_rng(0)
    for _ in range(10):
        agent.learn(mem, rng, 0)
    after = agent.q.state_dict()
    for name, value in after.items():
        layer = name.split(".")[0]
        if layer in ("head", "conv1"):
            assert torch.equal(value, before[name]), name
        else:
            assert not torch.equal(value, before[name]), name
    trainable = {id(p) for g in agent.optimizer.param_groups for p in g["params"]}
    assert id(agent.q.head.weight) not in trainable and id(agent.q.dense1.weight) in trainable


def test_hard_target_update_period() -> None:
    env = GridChaseEnv()
    mem = _memory(env, 100)
    agent = DQNAgent(env.observation_space, env.action_space, PLAIN, DQNConfig(target_update=3))
    rng = np.random.default_rng(0)
    start = agent.target.dense1.weight.clone()
    agent.learn(mem, rng, 0)
    agent.learn(mem, rng, 0)
    assert torch.equal(agent.target.dense1.weight, start)
    agent.learn(mem, rng, 0)
    assert torch.equal(agent.target.dense1.weight, agent.q.dense1.weight)


def test_act_greedy_and_epsilon() -> None:
    agent = _constant_q_agent([0.0, 0.0, 2.0, 1.0], DQNConfig())
    obs = GridChaseEnv().reset(seed=0)[0]
    assert agent.act(obs) == 2
    rng = np.random.default_rng(0)
    counts = np.bincount([agent.act(obs, 1.0, rng) for _ in range(4000)], minlength=4)
    assert np.abs(counts / 4000 - 0.25).max() < 0.03
    with pytest.raises(ValueError, match="rng"):
        agent.act(obs, 0.5)


def test_dqfd_pretraining_imitates_the_demonstrator() -> None:
    env = GridChaseEnv()
    demos = _memory(env, 400, seed=1, expert=True).transitions()
    mem = ReplayBuffer(ReplayConfig(capacity=1000, n_step=10, prioritized=True), (20, 20), 2)
    mem.add_demonstrations(demos)
    cfg = DQNConfig(dqfd=True, lr=1e-3)
    agent = DQNAgent(env.observation_space, env.action_space, NetworkConfig(), cfg, seed=0)
    pretrain(agent, mem, 600, np.random.default_rng(0))
    agree = np.mean(
        [
            agent.act({"image": demos.image[i], "scalars": demos.scalars[i]}) == demos.action[i]
            for i in range(len(demos))
        ]
    )
    assert agree >= 0.95  # measured 0.9975
    greedy = evaluate(agent, GridChaseEnv(), 100, seed=500)
    expert = evaluate(expert_action, GridChaseEnv(), 100, seed=500)
    assert expert["success_rate"] == 1.0
    assert greedy["success_rate"] >= 0.95  # measured 0.99 (AVX2), 0.98 (AVX512)
    # Its catches as quick as the expert's. (Not the mean over all episodes: one timeout
    # among 100 moves it by 0.2 steps, and which episodes fail moves with the CPU's float
    # arithmetic: 3.24 steps on an AVX2 CPU, 3.59 on an AVX512 one, the expert's 3.20.)
    t, te = greedy["time_to_catch_s"], expert["time_to_catch_s"]
    assert t["median"] == te["median"] and t["worst"] <= te["worst"] + 1.0  # one move


def test_state_dict_round_trip() -> None:
    env = GridChaseEnv()
    mem = _memory(env, 100)
    a = DQNAgent(env.observation_space, env.action_space, PLAIN, DQNConfig(), seed=0)
    a.freeze(("head",))
    a.learn(mem, np.random.default_rng(0), 0)
    b = DQNAgent(env.observation_space, env.action_space, PLAIN, DQNConfig(), seed=1)
    b.load_state_dict(a.state_dict())
    assert b.frozen == ("head",) and b.gradient_steps == 1
    for x, y in zip(a.q.parameters(), b.q.parameters(), strict=True):
        assert torch.equal(x, y)
    sa = a.learn(mem, np.random.default_rng(3), 0)
    sb = b.learn(mem, np.random.default_rng(3), 0)
    assert sa.loss == sb.loss


def test_transitions_helper_matches_memory() -> None:
    t = Transitions.allocate(3, (20, 20), 2)
    assert len(t) == 3 and t.image.dtype == np.uint8
