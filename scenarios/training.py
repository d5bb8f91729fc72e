"""The glue between scenario presets and the learning code: env factory, the thesis training
cases of a preset's ``[train]`` table as TrainConfig overrides, pretrained checkpoints and a
greedy policy for the UDP agent."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

PRETRAINED_DIR = Path(__file__).resolve().parent.parent / "agents" / "pretrained"
"""Shipped policy exports (``agents/pretrained/NAME.pt``), package data of ``agents``."""
PRETRAINED_PREFIX = "pretrained:"


def make_env(scenario: str, **overrides: Any) -> gym.Env:  # type: ignore[type-arg]
    """The registered environment of a preset (or .toml) by its ``[env] kind``."""
    import sim_bridge.envs
    from scenarios.presets import resolve

    sc = resolve(scenario)
    kind = sc.extra.get("env", {}).get("kind")
    if kind not in sim_bridge.envs.KIND_TO_ID:
        raise ValueError(f"scenario {sc.name!r} has no [env] kind (one of "
                         f"{sorted(sim_bridge.envs.KIND_TO_ID)}): not an environment preset")
    return gym.make(sim_bridge.envs.KIND_TO_ID[kind], scenario=sc, **overrides)


def thesis_overrides(scenario: str) -> dict[str, Any]:
    """TrainConfig overrides of a preset's ``[train]`` table (thesis Tables IV-V-VI)."""
    from scenarios.presets import resolve

    train = resolve(scenario).extra.get("train", {})
    out: dict[str, Any] = {}
    if "steps" in train:
        out["total_steps"] = int(train["steps"])
        out["replay.beta_steps"] = int(train["steps"])
    if "annealing_steps" in train:
        out["epsilon.anneal_steps"] = int(train["annealing_steps"])
    if "warmup_steps" in train:
        out["epsilon.warmup_steps"] = int(train["warmup_steps"])
    if "dueling" in train:
        out["network.dueling"] = bool(train["dueling"])
    if "replay" in train:
        out["replay.prioritized"] = train["replay"] == "prioritized"
    if "algorithm" in train:
        out["dqn.double"] = train["algorithm"] == "ddqn"
    if "freeze" in train:
        out["transfer.freeze"] = tuple(train["freeze"])
    if train.get("transfer_experiences"):  # the source's replay memory, not its weights
        out["transfer.weights"] = False
        out["transfer.replay"] = True
    return out


def source_label(path: str | Path) -> str:
    """How a checkpoint is named in what is written of it: ``pretrained:NAME`` for a shipped
    one, else the path as given (no machine's install folder in a shared file)."""
    p = Path(path)
    if p.suffix == ".pt" and p.resolve().parent == PRETRAINED_DIR:
        return PRETRAINED_PREFIX + p.stem
    return str(path)


def resolve_source(source: str) -> str:
    """``pretrained:NAME`` -> the shipped checkpoint file; anything else unchanged."""
    if source.startswith(PRETRAINED_PREFIX):
        name = source[len(PRETRAINED_PREFIX):]
        path = PRETRAINED_DIR / f"{name}.pt"
        if not path.is_file():
            known = sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt"))
            raise FileNotFoundError(f"no pretrained checkpoint {name!r} (shipped: {known})")
        return str(path)
    return source


def load_policy(source: str, scenario: str = "thesis/ch6-model1") -> Any:
    """A greedy obs -> action callable of a checkpoint, for the UDP agent."""
    from agents.train import load_agent

    env = make_env(scenario)
    try:
        agent, _ = load_agent(resolve_source(source), env.observation_space, env.action_space)
    finally:
        env.close()

    def policy(obs: dict[str, np.ndarray]) -> int:
        return int(agent.act(obs, 0.0))

    return policy


def expert_demonstrations(scenario: str, episodes: int, seed: int = 5_000_000,
                          first_episode_id: int = -1_000_000, base: str | None = None) -> Any:
    """Transitions of the scripted expert in the scenario's env (DQfD), keeping only its
    successful episodes; episode ``i`` resets with ``seed + i`` and has the id
    ``first_episode_id + i``. Counter3D / Counter2D: the discrete pursuit expert. Navigation:
    the policy ``base`` (a checkpoint: ``train --from``) with the random-drone guard
    (``agents.pilots.NavigationGuardExpert``)."""
    from agents.pilots import DiscretePursuitExpert, NavigationGuardExpert
    from agents.transfer import ReplayFilter, filter_transitions, record_episodes

    env = make_env(scenario)
    try:
        expert: Any
        if env.unwrapped.config.kind == "navigation":  # type: ignore[attr-defined]
            if base is None:
                raise ValueError(f"{scenario}: navigation demonstrations fly a base policy "
                                 "with the guard: give one (train --from RUN)")
            from agents.train import load_agent

            agent, _ = load_agent(resolve_source(base), env.observation_space,
                                  env.action_space)
            expert = NavigationGuardExpert(env, lambda obs: int(agent.act(obs, 0.0)))
        else:
            expert = DiscretePursuitExpert(env)
        table, records = record_episodes(env, expert, episodes, seed, first_episode_id)
    finally:
        env.close()
    return filter_transitions(table, records, ReplayFilter())
