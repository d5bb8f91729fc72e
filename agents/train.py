"""Training and evaluation loops over any env with the project's gymnasium interface.

The env is built by a factory (``make_env(scenario) -> gymnasium.Env``) so the CLI can plug in
``gymnasium.make(...)``; the loop uses only ``reset``/``step``, the spaces and ``info['outcome']``,
``info['crash_category']`` (and ``info['step_period_s']`` or ``info['sim_time']`` for times).

Run folder (see ``agents.checkpoint``): ``config.json``; ``metrics.csv`` one row per episode
(episode, step, return, steps, outcome, crash_category, epsilon, wall_time_s);
``rewards.csv`` one row per env step (step, episode, reward, action, and the learner's
true position north_m, east_m, down_m where the env's info gives one, ``info["position"]``:
the position maps of ``counterdrone report``); ``evaluations.csv`` one row per
greedy evaluation; with ``tensorboard`` the same figures and the losses under
``tensorboard/``; ``checkpoints/last.pt`` + ``replay-STEP.npz`` (written at episode ends, so a
killed run resumes exactly: same seed, same result) and ``checkpoints/best.pt``.

Episode ``i`` of training resets the env with seed ``seed * 1_000_003 + i``; evaluation episode
``j`` with ``eval_seed + j``. Exploration and replay sampling draw from one numpy Generator
seeded with ``seed`` whose state is checkpointed.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import statistics
import sys
import time
import types
import typing
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch

from agents.checkpoint import (
    BEST,
    CHECKPOINT_DIR,
    LAST,
    REPLAY_GLOB,
    atomic_write_json,
    atomic_write_text,
    eval_checkpoint_name,
    load_checkpoint,
    replay_name,
    resolve_checkpoint,
    save_checkpoint,
)
from agents.dqn import DQNAgent, DQNConfig, EpsilonSchedule, bf16_supported, pretrain
from agents.networks import NetworkConfig, image_shape_chw, observation_shapes
from agents.replay import ReplayConfig, Transitions, make_replay
from agents.transfer import TransferConfig, load_filtered_replay, load_weights

EnvFactory = Callable[..., gym.Env]
METRICS_HEADER = (
    "episode", "step", "return", "steps", "outcome", "crash_category", "epsilon", "wall_time_s"
)
SUCCESS_OUTCOMES = ("caught", "goal")
REWARDS_HEADER = ("step", "episode", "reward", "action", "north_m", "east_m", "down_m")
"""Columns of ``rewards.csv`` (runs from before the action and position columns have only
the first three; a resumed one keeps writing three)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; defaults are the thesis' (SPEC.md, Table C-1)."""

    scenario: str = ""
    """Scenario (env) name handed to the env factory."""
    total_steps: int = 75_000
    """Environment steps of training (Table C-1: 75,000)."""
    seed: int = 0
    """Seed of the network init, exploration, replay sampling and env resets."""
    train_interval: int = 1
    """Environment steps per gradient step (keras-rl default: 1)."""
    pretrain_steps: int = 1000
    """DQfD pre-training gradient steps when demonstrations are loaded (Table C-1: 1,000)."""
    dqfd_n_step: int = 10
    """n of the n-step returns when DQfD is on (Hester et al.: 10)."""
    eval_interval: int = 5000
    """Environment steps between greedy evaluations (0: only at the end)."""
    eval_episodes: int = 10
    """Greedy episodes per periodic evaluation."""
    eval_seed: int = 1_000_000
    """Reset seed of the first evaluation episode (then +1 per episode)."""
    checkpoint_interval: int = 5000
    """Environment steps between last-checkpoint + replay saves (at the next episode end)."""
    keep_eval_checkpoints: bool = False
    """Also keep the checkpoint of every periodic evaluation (``checkpoints/eval-STEP.pt``), so a
    checkpoint can be chosen afterwards on episodes of other presets or seeds."""
    save_replay: bool = True
    """Save the replay memory with the last checkpoint (needed for exact resume and transfer)."""
    success_outcomes: tuple[str, ...] = SUCCESS_OUTCOMES
    """Outcomes that count as success."""
    progress: bool = True
    """Show a tqdm progress bar."""
    tensorboard: bool = False
    """Also log scalars for TensorBoard into RUN/tensorboard (needs the tensorboard package:
    ``pip install 'counterdrone[tensorboard]'``): per episode return, steps, success over the
    last 100 and epsilon; per evaluation success, mean return and steps; the loss terms."""
    torch_threads: int = 1
    """torch CPU threads (ours: 1; 0: torch's default, one per core). On the idle 2-core dev
    machine 2 threads ran a Model-1 bf16 gradient step in 39 ms of wall time against 52 ms
    with one (600 training steps: 28.0 s against 33.6 s), and the 48,540-step Model-1 run
    took 46.9 min (64.7 min with one thread, beside a test loop and a sweep). Beside other
    work (a test suite, a second run) OpenMP's threads wait on each other and a step ran up
    to 8x slower: 2 only on an otherwise idle machine."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """JNN shape."""
    dqn: DQNConfig = field(default_factory=DQNConfig)
    """Learner."""
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    """Replay memory."""
    epsilon: EpsilonSchedule = field(default_factory=EpsilonSchedule)
    """Exploration schedule."""
    transfer: TransferConfig = field(default_factory=TransferConfig)
    """Start from an earlier run (weights and/or filtered experiences)."""


# --------------------------------------------------------------------------- config plumbing
def config_to_dict(config: Any) -> dict[str, Any]:
    """A (nested) config dataclass as JSON-ready dict."""
    out: dict[str, Any] = asdict(config)
    return out


def _with_defaults(saved: Mapping[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """``saved`` (a ``config_to_dict``) with every key it lacks taken from ``defaults``, nested
    configs key by key: a run's config from before an option existed reads as the option's
    default, which is how that run trained."""
    out = dict(saved)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(value, Mapping) and isinstance(out[key], Mapping):
            out[key] = _with_defaults(out[key], value)
    return out


def config_from_dict(cls: type[Any], data: Mapping[str, Any]) -> Any:
    """Rebuild a (nested) frozen config dataclass from ``config_to_dict`` output."""
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    names = {f.name for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in names:
            raise ValueError(f"{cls.__name__} has no field {key!r}")
        hint = hints[key]
        if dataclasses.is_dataclass(hint) and isinstance(value, Mapping):
            kwargs[key] = config_from_dict(hint, value)  # type: ignore[arg-type]
        elif isinstance(value, list):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def with_overrides(config: Any, overrides: Mapping[str, Any]) -> Any:
    """A copy of ``config`` with dotted-name overrides (``{'dqn.lr': 1e-3}``)."""
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[key] = value
    for head, sub in nested.items():
        flat[head] = with_overrides(getattr(config, head), sub)
    return dataclasses.replace(config, **flat)


def config_overrides(args: Mapping[str, Any], cls: type[Any]) -> dict[str, Any]:
    """The parsed options (``vars(namespace)``) that are (dotted) fields of the config class
    ``add_config_arguments`` generated them from; lists become tuples."""
    names: set[str] = set()

    def collect(c: type[Any], prefix: str) -> None:
        hints = typing.get_type_hints(c)
        for f in dataclasses.fields(c):
            if dataclasses.is_dataclass(hints[f.name]):
                collect(hints[f.name], f"{prefix}{f.name}.")
            else:
                names.add(f"{prefix}{f.name}")

    collect(cls, "")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in args.items() if k in names}


def _parse_optional(kind: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        return None if text.lower() in ("none", "null") else kind(text)

    return parse


def add_config_arguments(parser: argparse.ArgumentParser, cls: type[Any], prefix: str = "") -> None:
    """One ``--a.b`` option per (nested) field of a config dataclass, help from its docstring.

    Defaults are left out (argparse.SUPPRESS), so only given options override the config.
    """
    hints = typing.get_type_hints(cls)
    docs = _field_docs(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(hint):
            add_config_arguments(parser, hint, prefix=f"{name}.")  # type: ignore[arg-type]
            continue
        kw: dict[str, Any] = {"dest": name, "default": argparse.SUPPRESS, "help": docs.get(f.name)}
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if hint is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif origin is tuple:
            kw["nargs"] = "*"
            kw["type"] = args[0] if args and args[0] in (int, float) else str
        elif origin is Literal:
            kw["choices"] = list(args)
        elif origin in (typing.Union, types.UnionType) and type(None) in args:
            base = next(a for a in args if a is not type(None))
            kw["type"] = _parse_optional(base if base in (int, float) else str)
        elif hint in (int, float, str):
            kw["type"] = hint
        parser.add_argument(f"--{name}", **kw)


def _field_docs(cls: type[Any]) -> dict[str, str]:
    """Field docstrings (the string literal under each field) of a dataclass."""
    import ast
    import inspect

    try:
        tree = ast.parse(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for prev, node in zip(body, body[1:], strict=False):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            docs[prev.target.id] = node.value.value.replace("%", "%%")
    return docs


# ------------------------------------------------------------------------------- evaluation
def _episode_time(steps: int, info: Mapping[str, Any]) -> float:
    """Episode duration: steps x info['step_period_s'], else info['sim_time'], else steps."""
    if info.get("step_period_s") is not None:
        return steps * float(info["step_period_s"])
    if info.get("sim_time") is not None:
        return float(info["sim_time"])
    return float(steps)


def _outcome(info: Mapping[str, Any], terminated: bool, truncated: bool) -> str:
    """The episode's outcome name (info's, else 'timeout' on truncation, else 'unknown')."""
    outcome = info.get("outcome")
    if outcome is not None:
        return str(outcome)
    if truncated:
        return "timeout"
    return "unknown" if terminated else "unfinished"


def evaluate(
    policy: DQNAgent | Callable[[Mapping[str, np.ndarray]], int],
    env: gym.Env,
    episodes: int,
    seed: int = 1_000_000,
    success_outcomes: Sequence[str] = SUCCESS_OUTCOMES,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Greedy episodes with reset seeds ``seed, seed + 1, ...``; the evaluation summary.

    Returns episodes, success_rate, mean_return, max_return, min_return, mean_steps,
    time_to_catch_s {best, median, worst} over successful episodes (None if none), outcomes
    and crash_categories (counts).
    """
    act = policy.act if isinstance(policy, DQNAgent) else policy
    returns: list[float] = []
    steps_list: list[int] = []
    times: list[float] = []
    outcomes: Counter[str] = Counter()
    crashes: Counter[str] = Counter()
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        total, steps = 0.0, 0
        terminated = truncated = False
        while not (terminated or truncated):
            obs, reward, terminated, truncated, info = env.step(act(obs))
            total += float(reward)
            steps += 1
            if max_steps is not None and steps >= max_steps:
                break
        outcome = _outcome(info, terminated, truncated)
        outcomes[outcome] += 1
        if info.get("crash_category") is not None:
            crashes[str(info["crash_category"])] += 1
        if outcome in success_outcomes:
            times.append(_episode_time(steps, info))
        returns.append(total)
        steps_list.append(steps)
    n = max(episodes, 1)
    return {
        "episodes": episodes,
        "success_rate": sum(outcomes[o] for o in success_outcomes) / n,
        "mean_return": float(np.mean(returns)) if returns else math.nan,
        "max_return": max(returns) if returns else math.nan,
        "min_return": min(returns) if returns else math.nan,
        "mean_steps": float(np.mean(steps_list)) if steps_list else math.nan,
        "time_to_catch_s": {
            "best": min(times) if times else None,
            "median": statistics.median(times) if times else None,
            "worst": max(times) if times else None,
        },
        "outcomes": dict(sorted(outcomes.items())),
        "crash_categories": dict(sorted(crashes.items())),
    }


# -------------------------------------------------------------------------------- training
@dataclass
class TrainResult:
    """What a finished ``train`` call leaves."""

    out_dir: Path
    steps: int
    episodes: int
    best_eval: dict[str, Any] | None
    last_eval: dict[str, Any] | None
    wall_time_s: float
    demonstrations: int
    """Demonstration rows the replay memory holds (DQfD's permanent rows; 0 without)."""
    agent: DQNAgent = field(repr=False)


def _csv_rows(rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


def _truncate_csv(path: Path, keep: Callable[[list[str]], bool]) -> None:
    """Rewrite ``path`` (atomically) with its header and the rows ``keep`` accepts."""
    if not path.exists():
        return
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return
    atomic_write_text(path, _csv_rows([rows[0], *(r for r in rows[1:] if keep(r))]))


def _transfer_demonstrations(config: TrainConfig) -> Transitions | None:
    """The filtered experiences of the transfer source; an error if the filter keeps none."""
    t = config.transfer
    if t.from_run is None or not t.replay:
        return None
    kept = load_filtered_replay(t.from_run, t.filter)
    if len(kept) == 0:
        raise ValueError(
            f"transfer.replay: the filter {t.filter} kept no transition of {t.from_run}; "
            "loosen transfer.filter or drop transfer.replay"
        )
    return kept


TENSORBOARD_DIR = "tensorboard"
TENSORBOARD_LOSS_EVERY = 100
"""Gradient steps between logged loss values."""


class TensorBoardLog:
    """Scalars of a run for TensorBoard (torch's SummaryWriter). A resumed run purges events
    after the step it resumes from, as the CSV logs are cut there."""

    def __init__(self, folder: Path, step: int) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:
            raise RuntimeError("--tensorboard needs the tensorboard package (pip install "
                               f"'counterdrone[tensorboard]' or tensorboard): {exc}") from None
        self._writer = SummaryWriter(log_dir=str(folder), purge_step=step if step else None)

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        for tag, value in values.items():
            self._writer.add_scalar(tag, float(value), step)

    def close(self) -> None:
        self._writer.close()


def train(
    make_env: Callable[[], gym.Env],
    config: TrainConfig,
    out_dir: str | Path,
    demonstrations: Transitions | None = None,
    callback: Callable[[int, int], None] | None = None,
) -> TrainResult:
    """Train a DQN-family agent in ``make_env()``; resumes if ``out_dir`` holds a last checkpoint.

    ``demonstrations`` (and the transfer config's filtered replay) become permanent rows of the
    memory, switch DQfD on and are pre-trained on for ``pretrain_steps``. ``callback(step,
    episode)`` runs after every env step.
    """
    start_wall = time.monotonic()
    out = Path(out_dir)
    ckpt_dir = out / CHECKPOINT_DIR
    last_path, best_path = ckpt_dir / LAST, ckpt_dir / BEST
    resume = last_path.is_file()
    requested = config_to_dict(dataclasses.replace(config, total_steps=0, progress=False,
                                                   tensorboard=False))
    if resume:
        payload = load_checkpoint(last_path)
        saved = payload["requested"]
        legacy_fp32 = "precision" not in saved.get("dqn", {})
        if legacy_fp32:  # a run from before dqn.precision learnt in fp32 and resumes so
            saved = {**saved, "dqn": {**saved["dqn"], "precision": requested["dqn"]["precision"]}}
        # an option added since the run started is at its default there
        saved = _with_defaults(saved, config_to_dict(dataclasses.replace(
            TrainConfig(), total_steps=0, progress=False, tensorboard=False)))
        if saved != requested:
            raise ValueError(f"{out}: resuming with another config than the run was started with")
        config = dataclasses.replace(
            config_from_dict(TrainConfig, payload["config"]),
            total_steps=config.total_steps,
            progress=config.progress,
            tensorboard=config.tensorboard,
        )
        if legacy_fp32:
            config = dataclasses.replace(
                config, dqn=dataclasses.replace(config.dqn, precision="fp32")
            )
        demos = None
    else:
        parts = [d for d in (demonstrations, _transfer_demonstrations(config)) if d]
        demos = Transitions.concat(parts) if parts else None
        if demos is not None:
            config = dataclasses.replace(config, dqn=dataclasses.replace(config.dqn, dqfd=True))
        if config.dqn.dqfd:
            config = dataclasses.replace(
                config, replay=dataclasses.replace(config.replay, n_step=config.dqfd_n_step)
            )

    if config.torch_threads > 0:
        torch.set_num_threads(config.torch_threads)
    env = make_env()
    eval_env: gym.Env | None = None
    image_shape, n_scalars = observation_shapes(env.observation_space)
    image_space = env.observation_space["image"]  # type: ignore[index]
    agent = DQNAgent(
        env.observation_space, env.action_space, config.network, config.dqn, seed=config.seed
    )
    memory = make_replay(config.replay, image_shape, n_scalars, image_space.dtype)
    rng = np.random.default_rng(config.seed)
    step = episode = 0
    next_eval = config.eval_interval if config.eval_interval > 0 else config.total_steps
    next_ckpt = config.checkpoint_interval
    best_score: tuple[float, float] = (-math.inf, -math.inf)
    best_eval: dict[str, Any] | None = None
    last_eval: dict[str, Any] | None = None
    recent: deque[bool] = deque(maxlen=100)
    wall_offset = 0.0

    metrics_path, rewards_path = out / "metrics.csv", out / "rewards.csv"
    evals_path = out / "evaluations.csv"
    if resume:
        agent.load_state_dict(payload["agent"])
        loop = payload["loop"]
        if loop.get("replay") is not None:
            memory.load_state(ckpt_dir / loop["replay"])
        rng.bit_generator.state = loop["rng"]
        step, episode = int(loop["step"]), int(loop["episode"])
        next_eval, next_ckpt = int(loop["next_eval"]), int(loop["next_ckpt"])
        best_score = (float(loop["best_score"][0]), float(loop["best_score"][1]))
        best_eval = loop.get("best_eval")
        last_eval = loop.get("last_eval")
        recent.extend(bool(x) for x in loop["recent"])
        wall_offset = float(loop["wall_time_s"])
        _truncate_csv(metrics_path, lambda r: int(r[0]) < episode)
        _truncate_csv(rewards_path, lambda r: int(r[0]) <= step)
        with open(rewards_path, newline="") as fh:
            full_rewards = len(next(csv.reader(fh), [])) == len(REWARDS_HEADER)
        _truncate_csv(evals_path, lambda r: int(r[0]) <= step)
    else:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "config.json", config_to_dict(config))
        atomic_write_text(metrics_path, _csv_rows([METRICS_HEADER]))
        atomic_write_text(rewards_path, _csv_rows([REWARDS_HEADER]))
        full_rewards = True
        atomic_write_text(
            evals_path,
            _csv_rows([("step", "episode", "success_rate", "mean_return", "mean_steps")]),
        )
        t = config.transfer
        if t.from_run is not None and t.weights:
            load_weights(agent, t.from_run, t.freeze)
        if demos is not None:
            memory.add_demonstrations(demos)
            pretrain(agent, memory, config.pretrain_steps, rng)

    board = TensorBoardLog(out / TENSORBOARD_DIR, step) if config.tensorboard else None

    def elapsed() -> float:
        return wall_offset + time.monotonic() - start_wall

    def run_eval() -> None:
        nonlocal eval_env, best_score, best_eval, last_eval
        if eval_env is None:
            eval_env = make_env()
        result = evaluate(
            agent, eval_env, config.eval_episodes, config.eval_seed, config.success_outcomes
        )
        result["step"] = step
        last_eval = result
        row = (step, episode, result["success_rate"], result["mean_return"], result["mean_steps"])
        with open(evals_path, "a", newline="") as fh:
            fh.write(_csv_rows([row]))
        if board is not None:
            board.scalars(step, {"eval/success_rate": result["success_rate"],
                                 "eval/mean_return": result["mean_return"],
                                 "eval/mean_steps": result["mean_steps"]})
        if config.keep_eval_checkpoints:
            save_checkpoint(ckpt_dir / eval_checkpoint_name(step), checkpoint_payload(False))
        score = (float(result["success_rate"]), float(result["mean_return"]))
        if score > best_score:
            best_score, best_eval = score, result
            save_checkpoint(best_path, checkpoint_payload(finished=False))

    def checkpoint_payload(finished: bool, replay: str | None = None) -> dict[str, Any]:
        return {
            "format": 1,
            "agent": agent.state_dict(),
            "image_shape": list(image_shape),
            "n_scalars": n_scalars,
            "n_actions": agent.n_actions,
            "config": config_to_dict(config),
            "requested": requested,
            "loop": {
                "step": step,
                "episode": episode,
                "rng": rng.bit_generator.state,
                "next_eval": next_eval,
                "next_ckpt": next_ckpt,
                "best_score": list(best_score),
                "best_eval": best_eval,
                "last_eval": last_eval,
                "recent": list(recent),
                "wall_time_s": elapsed(),
                "finished": finished,
                "replay": replay,
            },
        }

    def save_last(finished: bool) -> None:
        name = replay_name(step) if config.save_replay else None
        if name is not None:
            memory.save(ckpt_dir / name)
        save_checkpoint(last_path, checkpoint_payload(finished, name))
        for old in ckpt_dir.glob(REPLAY_GLOB):
            if old.name != name:
                old.unlink()

    bar = None
    if config.progress:
        from tqdm import tqdm

        bar = tqdm(total=config.total_steps, initial=step, unit="step", dynamic_ncols=True)
    n_actions = agent.n_actions
    schedule = config.epsilon
    batch_size = config.dqn.batch_size
    try:
        while step < config.total_steps:
            obs, info = env.reset(seed=config.seed * 1_000_003 + episode)
            ep_return, ep_steps = 0.0, 0
            ep_rewards: list[tuple[Any, ...]] = []
            terminated = truncated = False
            while True:
                epsilon = schedule.value(step)
                if step < schedule.warmup_steps:
                    action = int(rng.integers(n_actions))
                else:
                    action = agent.act(obs, epsilon, rng)
                next_obs, reward, terminated, truncated, info = env.step(action)
                memory.add(
                    obs["image"], obs["scalars"], action, float(reward),
                    next_obs["image"], next_obs["scalars"], bool(terminated), bool(truncated),
                    episode,
                )
                step += 1
                ep_steps += 1
                ep_return += float(reward)
                pos = info.get("position")
                ep_rewards.append((step, episode, f"{float(reward):.6g}", action,
                                   *(("", "", "") if pos is None else
                                     (f"{pos[0]:.3f}", f"{pos[1]:.3f}", f"{pos[2]:.3f}"))))
                if (
                    step > schedule.warmup_steps
                    and step % config.train_interval == 0
                    and len(memory) >= batch_size
                ):
                    stats = agent.learn(memory, rng, step)
                    if board is not None and step % TENSORBOARD_LOSS_EVERY == 0:
                        board.scalars(step, {f"loss/{k}": getattr(stats, k) for k in (
                            "loss", "td_loss", "n_step_loss", "margin_loss", "l2_loss")})
                if bar is not None:
                    bar.update(1)
                if callback is not None:
                    callback(step, episode)
                if terminated or truncated or step >= config.total_steps:
                    break
                obs = next_obs
            outcome = _outcome(info, bool(terminated), bool(truncated))
            if terminated or truncated:
                memory.end_episode(episode, outcome, ep_return, ep_steps)
            recent.append(outcome in config.success_outcomes)
            crash = info.get("crash_category")
            row = (
                episode, step, f"{ep_return:.6g}", ep_steps, outcome,
                "" if crash is None else crash, f"{epsilon:.6g}", f"{elapsed():.3f}",
            )
            with open(metrics_path, "a", newline="") as fh:
                fh.write(_csv_rows([row]))
            with open(rewards_path, "a", newline="") as fh:
                fh.write(_csv_rows(ep_rewards if full_rewards else [r[:3] for r in ep_rewards]))
            if board is not None:
                board.scalars(step, {"episode/return": ep_return, "episode/steps": ep_steps,
                                     "episode/success_rate_100": sum(recent) / len(recent),
                                     "episode/epsilon": epsilon,
                                     "episode/caught": float(outcome in config.success_outcomes)})
            episode += 1
            if bar is not None:
                bar.set_postfix(
                    ep=episode, succ100=f"{sum(recent) / len(recent):.2f}", eps=f"{epsilon:.3f}",
                    refresh=False,
                )
            if step >= next_eval:  # once, though a long episode may span several intervals
                run_eval()
                while next_eval <= step:
                    next_eval += config.eval_interval if config.eval_interval > 0 else sys.maxsize
            if step >= next_ckpt and step < config.total_steps:
                while next_ckpt <= step:
                    next_ckpt += config.checkpoint_interval
                save_last(finished=False)
        if last_eval is None or last_eval["step"] != step:
            run_eval()
        save_last(finished=True)
    finally:
        if bar is not None:
            bar.close()
        if board is not None:
            board.close()
        env.close()
        if eval_env is not None:
            eval_env.close()
    return TrainResult(out, step, episode, best_eval, last_eval, elapsed(), memory.n_demo,
                       agent)


# ------------------------------------------------------------------------------ load / CLI
def load_agent(
    checkpoint: str | Path, observation_space: gym.Space, action_space: gym.Space
) -> tuple[DQNAgent, dict[str, Any]]:
    """The agent of a checkpoint (file or run folder, best first) and the checkpoint payload."""
    payload = load_checkpoint(resolve_checkpoint(checkpoint))
    image_shape, n_scalars = observation_shapes(observation_space)
    # A checkpoint from before the images' channel axis holds (H, W): the same network.
    if image_shape_chw(image_shape) != image_shape_chw(payload["image_shape"]) or \
            n_scalars != payload["n_scalars"]:
        raise ValueError(
            f"{checkpoint}: trained on image {payload['image_shape']} + {payload['n_scalars']} "
            f"scalars, env gives {list(image_shape)} + {n_scalars}"
        )
    network = config_from_dict(NetworkConfig, payload["config"]["network"])
    dqn = config_from_dict(DQNConfig, payload["config"]["dqn"])
    if dqn.precision == "bf16" and not bf16_supported():
        # Trained on a CPU with bf16; this one has none: act in fp32 (the master weights are
        # fp32 in every checkpoint), as 'auto' would here.
        dqn = dataclasses.replace(dqn, precision="auto")
    agent = DQNAgent(observation_space, action_space, network, dqn)
    agent.load_state_dict(payload["agent"])
    return agent, payload


def build_train_parser() -> argparse.ArgumentParser:
    """Parser of ``train SCENARIO --out runs/NAME [--steps N] [--from RUN] [--seed S] ...``."""
    p = argparse.ArgumentParser(prog="counterdrone train", description="Train a DQN-family agent.")
    p.add_argument("scenario", help="scenario / env name handed to the env factory")
    p.add_argument("--out", required=True, type=Path, help="run folder (resumed if it has one)")
    p.add_argument("--steps", dest="total_steps", type=int, default=argparse.SUPPRESS,
                   help="training steps (alias of --total_steps)")
    p.add_argument("--from", dest="transfer.from_run", default=argparse.SUPPRESS,
                   help="earlier run to transfer from (alias of --transfer.from_run)")
    p.add_argument("--config", type=Path, default=None,
                   help="JSON file of a TrainConfig (e.g. an earlier run's config.json)")
    p.add_argument("--json", action="store_true", help="print the final summary as JSON")
    add_config_arguments(p, TrainConfig)
    return p


def main_train(
    argv: Sequence[str] | None, make_env: EnvFactory, base: TrainConfig | None = None,
    demonstrations: Transitions | None = None,
) -> int:
    """``counterdrone train``: parse ``argv``, train in ``make_env(scenario)``; exit status."""
    parser = build_train_parser()
    args = vars(parser.parse_args(argv))
    if "total_steps" in args and args["total_steps"] <= 0:
        parser.error(f"--steps must be > 0, got {args['total_steps']}")
    out: Path = args.pop("out")
    as_json = args.pop("json")
    cfg_file = args.pop("config")
    config = base or TrainConfig()
    if cfg_file is not None:
        config = config_from_dict(TrainConfig, json.loads(cfg_file.read_text()))
    scenario = args.pop("scenario")
    config = with_overrides(config, {**args, "scenario": scenario})
    result = train(lambda: make_env(scenario), config, out, demonstrations=demonstrations)
    summary = {
        "run": str(result.out_dir),
        "steps": result.steps,
        "episodes": result.episodes,
        "wall_time_s": round(result.wall_time_s, 3),
        "demonstrations": result.demonstrations,
        "best_eval": result.best_eval,
        "last_eval": result.last_eval,
    }
    if as_json:
        print(json.dumps(summary, allow_nan=False, default=_json_default))
    else:
        ev = result.last_eval or {}
        print(
            f"{result.out_dir}: {result.steps} steps, {result.episodes} episodes, "
            f"{result.demonstrations} demonstration rows, {result.wall_time_s:.1f} s; last "
            f"evaluation success {ev.get('success_rate')}"
        )
    return 0


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def build_evaluate_parser() -> argparse.ArgumentParser:
    """Parser of ``evaluate (RUN|CHECKPOINT) --episodes N [--scenario NAME] --json``."""
    p = argparse.ArgumentParser(prog="counterdrone evaluate", description="Greedy evaluation.")
    p.add_argument("source", help="run folder (best checkpoint, else last) or checkpoint file")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--scenario", default=None, help="env to evaluate in (default: the run's)")
    p.add_argument("--seed", type=int, default=None, help="first reset seed (default: eval_seed)")
    p.add_argument("--which", choices=("best", "last"), default="best",
                   help="checkpoint of a run folder")
    p.add_argument("--max-steps", type=int, default=None, help="cut episodes after this many")
    p.add_argument("--sensors", default=None,
                   help="fly the agent's drone on this sensor profile (ideal, sih, gps, rtk; "
                   "default: the scenario's)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.add_argument("--out", default=None, metavar="FILE.json",
                   help="also write the summary to this JSON file (an input of "
                   "`counterdrone report`)")
    return p


def main_evaluate(argv: Sequence[str] | None, make_env: EnvFactory,
                  label: Callable[[Path], str] = str) -> int:
    """``counterdrone evaluate``: greedy episodes of a checkpoint; exit status. ``label``
    names the checkpoint in the summary (default: its path)."""
    parser = build_evaluate_parser()
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    path = resolve_checkpoint(args.source, args.which)
    payload = load_checkpoint(path)
    saved = payload["config"]
    scenario = args.scenario or saved.get("scenario")
    if not scenario:
        print(f"{path}: no scenario recorded; pass --scenario", file=sys.stderr)
        return 2
    env = make_env(scenario, **({} if args.sensors is None else {"sensors": args.sensors}))
    try:
        agent, _ = load_agent(path, env.observation_space, env.action_space)
        seed = args.seed if args.seed is not None else int(saved.get("eval_seed", 1_000_000))
        outcomes = tuple(saved.get("success_outcomes", SUCCESS_OUTCOMES))
        result = evaluate(agent, env, args.episodes, seed, outcomes, args.max_steps)
    finally:
        env.close()
    flown = getattr(env.unwrapped, "scenario", None)
    result = {"checkpoint": label(path), "scenario": scenario,
              "sensors": flown.sensors.name if flown is not None else None, **result}
    if not args.json:
        t = result["time_to_catch_s"]
        print(
            f"{path} on {scenario}: success {result['success_rate']:.2%} over {args.episodes} "
            f"episodes, mean return {result['mean_return']:.2f}, mean steps "
            f"{result['mean_steps']:.2f}, time to catch best/median/worst "
            f"{t['best']}/{t['median']}/{t['worst']} s"
        )
        print(f"outcomes {result['outcomes']}, crash categories {result['crash_categories']}")
    if args.json:
        print(json.dumps(result, default=_json_default))
    if args.out:  # written as `baseline --out` writes its result
        from agents.checkpoint import atomic_write_json
        from sim_bridge.files import jsonable

        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(Path(args.out), jsonable(result))
    return 0
