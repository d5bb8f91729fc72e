"""Throughput benchmark of the environments (``counterdrone bench``).

For each environment: single-process env steps per second with random actions, the same
drones' bare FDM ceiling (JSBSim with fixed ESC commands, measured in the same run), the
per-part breakdown (shares of profiled time by module), and the 2-process AsyncVectorEnv
throughput. Figures are ratios within one run: the machines are shared and noisy.

The single-process figures are measured on one core: the process (with any worker threads of
its libraries, such as open3d's ray casting) is pinned to one CPU while they run
(``single_process_cpus`` says how many it had; where CPU affinity cannot be set, all).
"""

from __future__ import annotations

import contextlib
import cProfile
import os
import pstats
import sys
import time
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np

from sim_bridge.airframe import AirframeConfig, F450Airframe

BENCH_ENVS: dict[str, tuple[str, str] | tuple[str, str, str]] = {
    "Navigation": ("counterdrone/Navigation-v0", "thesis/ch4-nav-1drones"),
    "Counter2D": ("counterdrone/Counter2D-v0", "thesis/ch5-case2.1"),
    "Counter3D": ("counterdrone/Counter3D-v0", "thesis/ch6-model1"),
    # Chapter VI Models 2-9 as the thesis ran them: the trained detector on the RGB frame
    # every step (the same env with the ground-truth box: thesis/ch6-model3).
    "Counter3D+detector": ("counterdrone/Counter3D-v0", "thesis/ch6-model3-detector"),
    # The learner on the consumer-GPS sensors and the estimator (traffic stays on truth).
    "Counter3D+sensors": ("counterdrone/Counter3D-v0", "thesis/ch6-model1", "gps"),
}

PARTS = {
    # The compiled inner loop runs inside the same C call as JSBSim (_inner_loop.advance):
    # "physics" includes it; ``inner_loop_us_per_frame`` measures it apart.
    "physics": ("airframe.py", "jsbsim", "_jsbsim", "_inner_loop"),
    "autopilot": ("autopilot.py", "control.py", "mixer.py", "commander.py", "lockstep.py",
                  "frames.py"),
    # The endpoint and the modules it wires (link.py alone would also match bench_link.py
    # and the pilot station's link.py).
    "mavlink": ("mavlink_endpoint.py", "autopilot_emulator/transports.py",
                "autopilot_emulator/link.py", "command_protocol.py", "param_protocol.py",
                "autopilot_emulator/setpoints.py", "autopilot_emulator/telemetry.py",
                "statustext.py", "mavlink_client.py", "pymavlink", "mavlink.py", "v20",
                "tlog.py"),
    "rendering": ("camera.py", "raster.py", "_raster", "open3d", "RaycastingScene"),
    "observation": ("observations.py", "cv2"),
    "reward": ("rewards.py",),
    "traffic_and_events": ("traffic.py", "events.py", "world.py"),
    "detector": ("detection/", "torch"),
    "sensors_estimator": ("sensors.py", "estimator.py", "filterpy", "battery.py"),
}


def _make(env_id: str, scenario: str, sensors: str | None = None
          ) -> gym.Env:  # type: ignore[type-arg]
    import sim_bridge.envs  # noqa: F401 - registers the ids

    return gym.make(env_id, scenario=scenario, sensors=sensors)


def _run(env: gym.Env, steps: int, seed: int) -> int:  # type: ignore[type-arg]
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    n = 0
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))  # type: ignore[attr-defined]
        n += 1
        if term or trunc:
            env.reset()
    return n


def _fdm_only_steps_per_s(drones: int, env_steps: float, physics_hz: float = 250.0) -> float:
    """Env steps per second the bare physics of ``drones`` F450s allows (1 s per step)."""
    afs = [F450Airframe(AirframeConfig(start_alt_m=20.0 + i)) for i in range(drones)]
    for af in afs:
        af.set_motor_commands(0.416, 0.416, 0.416, 0.416)
    n = int(round(physics_hz * env_steps))
    t = time.perf_counter()
    for _ in range(n):
        for af in afs:
            af.step()
    return n / physics_hz / (time.perf_counter() - t)


def _inner_loop_cost(frames: int = 2500) -> dict[str, Any]:
    """Microseconds per vehicle-frame: a hovering F450 flown by ``LockstepSim.advance`` (FDM +
    inner loop + the outer loop at its ticks) against the same FDM run bare."""
    from sim_bridge.lockstep import LockstepSim

    sim = LockstepSim()
    sim.add_vehicle(AirframeConfig(start_alt_m=20.0), airborne=True)
    sim.advance(250)
    t = time.perf_counter()
    sim.advance(frames)
    flown = (time.perf_counter() - t) / frames * 1e6
    seconds = frames / sim.physics_hz
    bare = 1e6 / (_fdm_only_steps_per_s(1, seconds, sim.physics_hz) * sim.physics_hz)
    return {"flown_us_per_frame": flown, "fdm_only_us_per_frame": bare,
            "inner_loop": sim.vehicles[0].autopilot.inner_loop}


def _breakdown(env: gym.Env, steps: int) -> dict[str, float]:  # type: ignore[type-arg]
    prof = cProfile.Profile()
    prof.enable()
    _run(env, steps, 123)
    prof.disable()
    stats = pstats.Stats(prof)
    totals = dict.fromkeys([*PARTS, "other"], 0.0)
    for (filename, _line, func), (_cc, _nc, tt, _ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        where = f"{filename}:{func}"
        for part, keys in PARTS.items():
            if any(k in where for k in keys):
                totals[part] += tt
                break
        else:
            totals["other"] += tt
    total = sum(totals.values()) or 1.0
    return {k: v / total for k, v in totals.items()}


def _vector_steps_per_s(env_id: str, scenario: str, steps: int, sensors: str | None = None
                        ) -> float:
    vec = gym.vector.AsyncVectorEnv([lambda: _make(env_id, scenario, sensors)] * 2,
                                    autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
    try:
        vec.reset(seed=7)
        rng = np.random.default_rng(7)
        t = time.perf_counter()
        for _ in range(steps):
            vec.step(rng.integers(0, vec.single_action_space.n, size=2))  # type: ignore[attr-defined]
        return 2 * steps / (time.perf_counter() - t)
    finally:
        vec.close()


@contextlib.contextmanager
def one_core() -> Iterator[int]:
    """Pin this process (all its threads) to one of its CPUs; yields the CPUs it runs on."""
    if not hasattr(os, "sched_setaffinity"):
        yield os.cpu_count() or 1
        return
    allowed = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(allowed)})
    except OSError:
        yield len(allowed)
        return
    # torch (the detector) must not run a second intra-op thread on the same core: its
    # OpenMP threads would take turns spinning (x20 slower than one thread).
    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch is not None else None
    if torch is not None:
        torch.set_num_threads(1)
    try:
        yield 1
    finally:
        os.sched_setaffinity(0, allowed)
        if torch is not None and threads is not None:
            torch.set_num_threads(threads)


def bench(steps: int = 30, vector_steps: int = 20, only: list[str] | None = None
          ) -> dict[str, Any]:
    out: dict[str, Any] = {"envs": {}, "steps_per_measure": steps}
    with one_core() as cpus:
        out["single_process_cpus"] = cpus
        out["per_frame"] = _inner_loop_cost()
    for name, row in BENCH_ENVS.items():
        if only and name not in only:
            continue
        env_id, scenario = row[0], row[1]
        sensors = row[2] if len(row) > 2 else None  # type: ignore[misc]
        env = _make(env_id, scenario, sensors)
        unwrapped: Any = env.unwrapped
        with one_core():
            _run(env, 3, 0)  # warm-up
            t = time.perf_counter()
            n = _run(env, steps, 1)
            sps = n / (time.perf_counter() - t)
            drones = len(unwrapped.ss.vehicles)
            fdm = _fdm_only_steps_per_s(drones, max(5, steps // 3))
            breakdown = _breakdown(env, max(5, steps // 3))
        period = unwrapped.config.agent_period_s
        out["envs"][name] = {
            "env_id": env_id,
            "scenario": scenario,
            "sensors": unwrapped.scenario.sensors.name,
            "drones": drones,
            "renderer": unwrapped.ss.camera.renderer,
            "env_steps_per_s": sps,
            "realtime_factor": sps * period,
            "fdm_only_steps_per_s": fdm,
            "ratio_to_fdm_only": sps / fdm,
            "breakdown": breakdown,
            "vector_2proc_steps_per_s": _vector_steps_per_s(env_id, scenario, vector_steps,
                                                            sensors),
        }
        env.close()
    envs = out["envs"]
    if "Counter3D" in envs and "Counter3D+sensors" in envs:
        with one_core():
            envs["Counter3D+sensors"]["ratio_to_Counter3D"] = _interleaved_ratio(
                BENCH_ENVS["Counter3D"], BENCH_ENVS["Counter3D+sensors"], steps)
    return out


def _interleaved_ratio(row_a: tuple[str, ...], row_b: tuple[str, ...], steps: int) -> float:
    """Steps per second of row_b over row_a, stepped in turn (one step of each, CPU time of
    this process): both see the same machine load, unlike two measurements one after the
    other on a shared machine."""
    envs = [_make(r[0], r[1], r[2] if len(r) > 2 else None) for r in (row_a, row_b)]
    rngs = [np.random.default_rng(1), np.random.default_rng(1)]
    cpu = [0.0, 0.0]
    try:
        for env in envs:
            env.reset(seed=1)
            _run(env, 2, 0)
        for _ in range(steps):
            for i, env in enumerate(envs):
                t = time.process_time()
                _, _, term, trunc, _ = env.step(int(rngs[i].integers(env.action_space.n)))  # type: ignore[attr-defined]
                if term or trunc:
                    env.reset()
                cpu[i] += time.process_time() - t
    finally:
        for env in envs:
            env.close()
    return cpu[0] / cpu[1]


# ------------------------------------------------------------------------------ the learner
def _learner_setup(precision: str, image_shape: tuple[int, ...], n_scalars: int,
                   n_actions: int, rows: int, seed: int, reference: bool = False
                   ) -> tuple[Any, Any, np.random.Generator]:
    """A Model-1 agent (the thesis config: DDQN, dueling 'avg', batch 32, Adam, tau) of
    ``precision`` (the plain fp32 step where ``reference``) and a prioritized memory of
    ``rows`` random transitions."""
    from agents.dqn import DQNAgent, DQNConfig
    from agents.networks import NetworkConfig
    from agents.replay import ReplayConfig, make_replay

    space = gym.spaces.Dict({
        "image": gym.spaces.Box(0, 255, image_shape, np.uint8),
        "scalars": gym.spaces.Box(-1000.0, 1000.0, (n_scalars,), np.float32),
    })
    agent = DQNAgent(space, gym.spaces.Discrete(n_actions), NetworkConfig(dueling=True),
                     DQNConfig(double=True, precision=precision,  # type: ignore[arg-type]
                               reference=reference), seed=seed)
    memory = make_replay(ReplayConfig(prioritized=True), image_shape, n_scalars)
    rng = np.random.default_rng(seed)
    for i in range(rows):
        image = rng.integers(0, 256, image_shape, dtype=np.uint8)
        nxt = rng.integers(0, 256, image_shape, dtype=np.uint8)
        memory.add(image, rng.normal(size=n_scalars).astype(np.float32),
                   int(rng.integers(n_actions)), float(rng.normal()), nxt,
                   rng.normal(size=n_scalars).astype(np.float32), bool(rng.random() < 0.05),
                   False, i // 60)
    return agent, memory, rng


def _learner_worker(conn: Any, precision: str, image_shape: tuple[int, ...], n_scalars: int,
                    n_actions: int, rows: int, seed: int, threads: int,
                    reference: bool = False) -> None:
    """One path of ``bench_learner`` in its own process: on each message ``steps``, that many
    ``learn`` calls; answers (CPU seconds, wall seconds). Sends its precision first."""
    import torch

    torch.set_num_threads(threads)
    agent, memory, rng = _learner_setup(precision, image_shape, n_scalars, n_actions, rows, seed,
                                        reference)
    for _ in range(2):  # warm-up: first-call allocations and oneDNN kernel set-up
        agent.learn(memory, rng, 1000)
    from agents.networks import count_parameters

    conn.send((agent.precision, count_parameters(agent.q), agent.config.batch_size))
    while (steps := conn.recv()) is not None:
        c, w = time.process_time(), time.perf_counter()
        for _ in range(steps):
            agent.learn(memory, rng, 1000)
        conn.send((time.process_time() - c, time.perf_counter() - w))


def _learner_pair(steps: int, rounds: int, image_shape: tuple[int, ...], n_scalars: int,
                  n_actions: int, rows: int, seed: int, threads: int
                  ) -> tuple[dict[str, tuple[str, int, int]], dict[str, list[float]],
                             dict[str, list[float]]]:
    """One fresh reference process and one fresh default process, ``rounds`` rounds of
    ``steps`` ``learn`` calls each, alternating: their (precision, parameters, batch) and the
    CPU and wall seconds of each round, per path."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    workers: dict[str, tuple[Any, Any]] = {}
    cpu: dict[str, list[float]] = {"reference": [], "default": []}
    wall: dict[str, list[float]] = {"reference": [], "default": []}
    info: dict[str, tuple[str, int, int]] = {}
    try:
        for name, precision in (("reference", "fp32"), ("default", "auto")):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_learner_worker, daemon=True, args=(
                child, precision, image_shape, n_scalars, n_actions, rows, seed, threads,
                name == "reference"))
            proc.start()
            workers[name] = (proc, parent)
        for name, (_, conn) in workers.items():
            info[name] = conn.recv()
        for _ in range(rounds):
            for name, (_, conn) in workers.items():
                conn.send(steps)
                c, w = conn.recv()
                cpu[name].append(c)
                wall[name].append(w)
    finally:
        for proc, conn in workers.values():
            with contextlib.suppress(OSError, BrokenPipeError):
                conn.send(None)
            proc.join(timeout=30)
            if proc.is_alive():
                proc.terminate()
    return info, cpu, wall


LEARNER_PROCESSES = 3
"""Fresh process pairs ``bench_learner`` runs by default (``bench --learner-processes``)."""


def bench_learner(steps: int = 10, rounds: int = 5, image_shape: tuple[int, ...] = (1, 144, 256),
                  n_scalars: int = 4, n_actions: int = 5, rows: int = 1000, seed: int = 0,
                  processes: int = LEARNER_PROCESSES) -> dict[str, Any]:
    """Gradient steps per second of the fp32 reference (``DQNConfig.reference``: the plain
    autograd step) and the default learner (``precision`` 'auto'), Model-1 network and batch
    by default, measured in one run: ``rounds`` rounds of ``steps`` ``learn`` calls (sample,
    forward, backward, Adam, target update, priorities), the two paths alternating.

    Each path runs in its own fresh process (as ``counterdrone train`` does), so process-wide
    state one path sets (the default path's allocator settings, oneDNN caches) does not reach
    the other; they never run at the same time. ``processes`` such pairs run one after the
    other: on the shared dev VMs the same step took 45-65 ms from one fresh process to the
    next (each steady within itself), so one pair's ratio carries that luck. Per path the
    rate is the median over the pairs of each pair's median round (``per_process`` lists
    them). The rate is per second of the worker's CPU time (the machines are shared; the
    learner runs ``TrainConfig.torch_threads`` torch threads, as training does);
    ``wall_gradient_steps_per_s`` is the same from the wall clock."""
    from agents.train import TrainConfig

    if processes < 1 or steps < 1 or rounds < 1:
        raise ValueError("bench_learner needs at least one process pair, round and step")
    threads = max(1, TrainConfig().torch_threads)
    info: dict[str, tuple[str, int, int]] = {}
    rates: dict[str, list[float]] = {"reference": [], "default": []}
    wall_rates: dict[str, list[float]] = {"reference": [], "default": []}
    for _ in range(processes):
        info, cpu, wall = _learner_pair(steps, rounds, image_shape, n_scalars, n_actions, rows,
                                        seed, threads)
        for name in rates:
            rates[name].append(steps / float(np.median(cpu[name])))
            wall_rates[name].append(steps / float(np.median(wall[name])))
    out: dict[str, Any] = {
        "network": {"image_shape": list(image_shape), "n_scalars": n_scalars,
                    "n_actions": n_actions, "parameters": info["reference"][1],
                    "batch_size": info["reference"][2]},
        "steps_per_round": steps, "rounds": rounds, "processes": processes,
        "torch_threads": threads, "clock": "process CPU time",
    }
    for name in rates:
        out[name] = {
            "precision": info[name][0],
            "step": "reference" if name == "reference" else "fused",
            "gradient_steps_per_s": float(np.median(rates[name])),
            "wall_gradient_steps_per_s": float(np.median(wall_rates[name])),
            "per_process": rates[name],
        }
    out["default"]["requested"] = "auto"
    out["ratio"] = out["default"]["gradient_steps_per_s"] / out["reference"]["gradient_steps_per_s"]
    out["wall_ratio"] = (out["default"]["wall_gradient_steps_per_s"]
                         / out["reference"]["wall_gradient_steps_per_s"])
    out["per_process_ratio"] = [d / r for d, r in zip(rates["default"], rates["reference"],
                                                      strict=True)]
    return {"learner": out}
