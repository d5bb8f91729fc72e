"""The ``counterdrone`` command line.

Every command that measures something accepts ``--json`` and then prints one JSON object as
the last line of its output (the project's command-line contract).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from sim_bridge.files import atomic_write_text, jsonable


def emit_json(obj: dict[str, Any], print_it: bool = True, path: Path | None = None) -> None:
    """Print obj as one JSON line; also write it to path when given (atomically)."""
    text = json.dumps(jsonable(obj), allow_nan=False)
    if path is not None:
        atomic_write_text(path, text + "\n")
    if print_it:
        print(text)


def _cmd_validate_flight(args: argparse.Namespace) -> int:
    from scenarios.validate_flight import check, format_table, validate_flight

    try:
        out = validate_flight(args.plot, tuple(args.wind), args.turbulence, args.seed,
                              sensors=args.sensors, hover_s=args.hover_s)
    except ValueError as exc:
        raise SystemExit(f"counterdrone validate-flight: {exc}") from None
    failed = [k for k, ok in check(out).items() if not ok]
    if not args.json:
        print(format_table(out))
        if args.plot is not None:
            print(f"plots written to {args.plot}/")
    if failed:
        print(f"acceptance bounds not met: {', '.join(failed)}", file=sys.stderr)
    emit_json(out, print_it=args.json, path=args.json_out)
    return 0


def _cmd_bridge(args: argparse.Namespace) -> int:
    import signal

    from sim_bridge.bridge import DEFAULT_URLS, Bridge, BridgeConfig

    key = None
    if args.signing_key is not None:
        try:
            key = bytes.fromhex(args.signing_key)
        except ValueError:
            print("--signing-key: not a hex string", file=sys.stderr)
            return 2
        if len(key) != 32:
            print(f"--signing-key: need 32 bytes (64 hex digits), got {len(key)}",
                  file=sys.stderr)
            return 2
    from scenarios.presets import resolve

    cfg = BridgeConfig(scenario=args.scenario, speed=args.speed,
                       urls=tuple(args.mavlink or DEFAULT_URLS), tlog=args.tlog,
                       signing_key=key, seed=args.seed, resolver=resolve,
                       world_url=args.world, world_hz=args.world_hz,
                       until_event=args.until_event, sensors=args.sensors,
                       lockstep=args.lockstep)
    bridge = Bridge(cfg)
    stop = {"flag": False}

    def on_signal(signum: int, frame: object) -> None:
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        lines = bridge.open()
    except (ValueError, OSError) as exc:  # ScenarioError is a ValueError
        print(f"bridge: {exc}", file=sys.stderr)
        bridge.close()
        return 2
    sensors = bridge.sensors.name if bridge.sensors is not None else "?"
    print(f"counterdrone bridge: scenario {cfg.scenario}, sensors {sensors}, speed "
          f"x{cfg.speed:g}, vehicle sysid 1 compid 1{', signed' if key else ''}")
    for line in lines:
        print(f"  {line}")
    if cfg.tlog is not None:
        print(f"  recording every frame to {cfg.tlog}")
    print("Ctrl-C stops", flush=True)
    try:
        bridge.run(lambda: stop["flag"], args.duration)
    finally:
        out = bridge.summary()
        bridge.close()
    print(f"bridge stopped at t={out['sim_time_s']:.2f} s; rejected {out['rejected_total']} "
          f"frames {out['rejected']}", flush=True)
    emit_json(out, print_it=args.json)
    return 0


def _cmd_pilot(args: argparse.Namespace) -> int:
    try:
        from scenarios.pilot_station.episodes import StationConfig
        from scenarios.pilot_station.server import run_station
    except ImportError as exc:
        print(f"pilot: the station needs the 'station' extra (pip install "
              f"'counterdrone[station]'): {exc}", file=sys.stderr)
        return 2
    from scenarios.presets import resolve

    size = None
    if args.camera is not None:
        w, _, h = args.camera.partition("x")
        if not (w.isdigit() and h.isdigit()) or not (16 <= int(w) <= 1920 and
                                                     16 <= int(h) <= 1080):
            print(f"--camera {args.camera!r}: expected WIDTHxHEIGHT within 16x16..1920x1080",
                  file=sys.stderr)
            return 2
        size = (int(w), int(h))
    try:
        cfg = StationConfig(scenario=args.scenario, pilot=args.pilot, mode=args.mode,
                            out_dir=args.out, urls=tuple(args.mavlink or
                                                         ("udpout:127.0.0.1:14550",)),
                            speed=args.speed, fps=args.fps, seed=args.seed,
                            camera_size=size, sensors=args.sensors,
                            time_limit_s=args.time_limit)
        resolve(cfg.scenario)
    except ValueError as exc:  # ScenarioError is a ValueError
        print(f"pilot: {exc}", file=sys.stderr)
        return 2
    return run_station(cfg, resolve, host=args.host, port=args.port, open_browser=args.open,
                       video_url=args.video)


def _cmd_compare(args: argparse.Namespace) -> int:
    from scenarios.compare import box_plot, compare, markdown
    from sim_bridge.files import atomic_write_text

    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    try:
        result = compare(args.episodes, methods, drl_3d=args.drl_3d, drl_2d=args.drl_2d,
                         pilots_dir=args.pilots, seed=args.seed,
                         progress=None if args.json else print)
    except (ValueError, FileNotFoundError) as exc:
        print(f"compare: {exc}", file=sys.stderr)
        return 2
    md = markdown(result)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "compare.md", md)
    box_plot(result, args.out / "time_to_catch.png")
    result["files"] = [str(args.out / "compare.md"), str(args.out / "time_to_catch.png")]
    if not args.json:
        print(md)
        print("wrote " + ", ".join(result["files"]))
    emit_json(result, print_it=args.json)
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from scenarios.presets import resolve
    from sim_bridge.bridge import replay

    out = replay(args.tlog, args.scenario, resolver=resolve)
    if not args.json:
        for key, value in out.items():
            print(f"{key:28s} {value}")
    emit_json(out, print_it=args.json)
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    import statistics
    import time

    import cv2

    from scenarios.presets import resolve
    from sim_bridge.render_io import top_down_map, write_frame
    from sim_bridge.scenario_sim import ScenarioSim

    scenario = resolve(args.scenario)
    ss = ScenarioSim(scenario, world_seed=args.seed)
    ss.run(args.settle)
    frame = ss.render()
    times = []
    for _ in range(args.frames):
        t = time.perf_counter()
        frame = ss.render()
        times.append((time.perf_counter() - t) * 1e3)
    out = Path(args.out)
    paths = write_frame(out, frame, scenario.camera.max_range_m)
    map_path = out / "map.png"
    cv2.imwrite(str(map_path), top_down_map(ss))
    paths.append(map_path)
    result = {
        "scenario": scenario.name,
        "width": scenario.camera.width,
        "height": scenario.camera.height,
        "render_ms": statistics.median(times),
        "render_ms_max": max(times),
        "frames": args.frames,
        "obstacles": ss.world.obstacle_counts(),
        "drones_in_view": int(len(set(frame.drone_index[frame.drone_index >= 0].tolist()))),
        "files": [str(p) for p in paths],
    }
    if not args.json:
        print(f"{scenario.name}: {result['width']}x{result['height']} depth + RGB in "
              f"{result['render_ms']:.2f} ms (median of {args.frames})")
        print(f"obstacles: {result['obstacles']}")
        print("wrote " + ", ".join(result["files"]))
    emit_json(result, print_it=args.json)
    return 0


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from scenarios.presets import preset_names, resolve

    rows: list[dict[str, Any]] = []
    for name in preset_names():
        sc = resolve(name)
        world = sc.build_world()
        rows.append({"name": name, "description": sc.description,
                     "obstacles": world.obstacle_counts(),
                     "drones": 1 + len(sc.drones)})
    if not args.json:
        for r in rows:
            counts = " ".join(f"{k}={v}" for k, v in r["obstacles"].items())
            print(f"{r['name']:32s} drones={r['drones']}  {counts}")
    emit_json({"scenarios": rows}, print_it=args.json)
    return 0


def _cmd_baseline(args: argparse.Namespace) -> int:
    import gymnasium as gym

    import sim_bridge.envs
    from agents.pilots import PILOTS
    from scenarios.presets import resolve
    from sim_bridge.envs.pilot_runner import evaluate_pilot

    scenario = resolve(args.scenario)
    kind = scenario.extra.get("env", {}).get("kind", "counter3d")
    env: Any = gym.make(sim_bridge.envs.KIND_TO_ID[kind], scenario=scenario,
                        sensors=args.sensors).unwrapped
    if env.scenario.drones == () or env.scenario.drones[0].role != "target":
        raise SystemExit(f"scenario {scenario.name!r} has no target drone to pursue")
    pilot = PILOTS[args.pilot](speed_m_s=args.speed)
    result = evaluate_pilot(env, pilot, args.episodes, args.seed)
    if not args.json:
        t = result["time_to_catch_s"]
        times = "/".join("-" if t[k] is None else f"{t[k]:.2f}"
                         for k in ("best", "median", "worst"))
        print(f"{args.pilot} on {scenario.name}: success {result['success_rate']:.0%} over "
              f"{args.episodes} episodes; time to catch best/median/worst {times} s")
        print(f"outcomes {result['outcomes']}  crash categories {result['crash_categories']}")
    emit_json(result, print_it=args.json)
    if args.out:
        from agents.checkpoint import atomic_write_json

        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(Path(args.out), jsonable(result))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from scenarios.bench import bench, bench_learner

    if args.station:
        from scenarios.pilot_station.bench import bench_station

        result = bench_station(changes=args.station_changes)
        if not args.json:
            r = result["station"]
            for key, what in (("stick_to_endpoint", "stick change in the page to "
                               "MANUAL_CONTROL at the endpoint"),
                              ("stick_to_endpoint_cdp", "  the same from Playwright's call"),
                              ("frame_rendered_to_drawn", "frame rendered to frame drawn in "
                               "the page")):
                v = r[key]
                print(f"{what}: median {v['median_ms']} ms, p95 {v['p95_ms']} ms "
                      f"({v['n']} samples)")
        emit_json(result, print_it=args.json)
        return 0
    if args.learner:
        if min(args.learner_steps, args.rounds, args.learner_processes) < 1:
            print("counterdrone bench: --learner-steps, --rounds and --learner-processes must "
                  "be at least 1", file=sys.stderr)
            return 2
        result = bench_learner(steps=args.learner_steps, rounds=args.rounds,
                               processes=args.learner_processes)
        if not args.json:
            r = result["learner"]
            print(f"learner, Model-1 JNN ({r['network']['parameters']:,} parameters, batch "
                  f"{r['network']['batch_size']}, {r['torch_threads']} torch thread): "
                  f"reference fp32 {r['reference']['gradient_steps_per_s']:.2f} gradient "
                  f"steps/s, default {r['default']['precision']} "
                  f"{r['default']['gradient_steps_per_s']:.2f}; ratio {r['ratio']:.2f} "
                  f"(CPU time; wall clock {r['wall_ratio']:.2f}); per process pair "
                  + ", ".join(f"{x:.2f}" for x in r["per_process_ratio"]))
        emit_json(result, print_it=args.json)
        return 0
    result = bench(args.steps, args.vector_steps, args.env)
    if not args.json:
        pf = result["per_frame"]
        print(f"per vehicle-frame: flown {pf['flown_us_per_frame']:.1f} us (inner loop "
              f"{pf['inner_loop']}), FDM alone {pf['fdm_only_us_per_frame']:.1f} us")
        for name, r in result["envs"].items():
            print(f"{name:11s} {r['env_steps_per_s']:6.1f} steps/s ({r['drones']} drones), "
                  f"FDM-only ceiling {r['fdm_only_steps_per_s']:6.1f} (ratio "
                  f"{r['ratio_to_fdm_only']:.2f}), 2-proc vector "
                  f"{r['vector_2proc_steps_per_s']:6.1f} steps/s")
            print("            " + "  ".join(f"{k} {v:.0%}" for k, v in r["breakdown"].items()))
    emit_json(result, print_it=args.json)
    return 0


def _cmd_transfer_metrics(args: argparse.Namespace) -> int:
    from agents.tl_metrics import compare

    try:
        out = compare(args.scratch, args.transfer, args.window, args.threshold, args.success)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"counterdrone transfer-metrics: {exc}") from None
    if not args.json:
        a, b = out["scratch"], out["transfer"]
        print(f"{'':34s}{'scratch':>14s}{'transfer':>14s}")
        for key in ("first_curve_point", "first_eval_mean_return", "time_to_threshold_steps",
                    "eval_time_to_success_steps", "last_curve_point", "crashed_episodes",
                    "episodes"):
            print(f"{key:34s}{_fmt(a[key]):>14s}{_fmt(b[key]):>14s}")
        print(f"jump-start (curve / first eval): {_fmt(out['jump_start_curve'])} / "
              f"{_fmt(out['jump_start_first_eval'])}; time to threshold shorter: "
              f"{out['time_to_threshold_shorter']}")
    emit_json(out, print_it=args.json)
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from scenarios.sweep import SweepError, inline_sweep, load_sweep, plan_sweep, run_sweep

    inline = args.scenario is not None
    try:
        if args.file is not None and inline:
            raise SweepError("counterdrone sweep: give a sweep file or --scenario, not both")
        if args.file is not None:
            sweep = load_sweep(args.file)
        elif inline:
            if not args.out:
                raise SweepError("counterdrone sweep: an inline sweep needs --out DIR")
            sweep = inline_sweep(args.scenario, args.seeds or [0], args.set, args.out,
                                 args.episodes, args.cpus_per_run)
        else:
            raise SweepError("counterdrone sweep: give a sweep file or --scenario ... --out")
    except SweepError as exc:
        print(exc, file=sys.stderr)
        return 2
    if args.plan:
        try:
            plan = plan_sweep(sweep)
        except SweepError as exc:
            print(exc, file=sys.stderr)
            return 2
        if not args.json:
            print(f"sweep {plan['sweep']}: {len(plan['runs'])} runs, {plan['steps']:,} steps, "
                  f"{plan['steps_to_train']:,} to train, {plan['cpus_per_run']} CPUs a run")
            for r in plan["runs"]:
                state = (f"resumes at {r['steps_done']:,}" if r["status"] == "resumed"
                         else r["status"])
                print(f"  {r['name']}: {r['steps']:,} steps, {state}"
                      + (f", from {r['from']}" if r["from"] else "") + f"  {r['dir']}")
        emit_json(plan, print_it=args.json)
        return 0
    quiet = args.json
    summary = run_sweep(sweep, args.address, args.num_cpus,
                        say=(lambda text: print(text, file=sys.stderr)) if quiet else print)
    emit_json(summary, print_it=args.json)
    failed = [r["name"] for r in summary["runs"] if r["status"] == "failed"]
    return 1 if failed else 0


def _cmd_report(args: argparse.Namespace) -> int:
    from scenarios.report import ReportError, write_report

    while True:
        try:
            index = write_report([Path(r) for r in args.runs], Path(args.out))
        except ReportError as exc:
            print(exc, file=sys.stderr)
            return 2
        if args.watch is None:
            break
        print(f"report: {len(index['figures'])} figures in {args.out}; again in "
              f"{args.watch:g} s (Ctrl-C stops)", file=sys.stderr)
        try:
            time.sleep(args.watch)
        except KeyboardInterrupt:
            break
    emit_json(index, print_it=args.json)
    if not args.json:
        print(f"{len(index['figures'])} figures, {len(index['tables']['rows'])} table rows "
              f"in {args.out}")
    return 0


def _fmt(v: object) -> str:
    return "-" if v is None else (f"{v:.1f}" if isinstance(v, float) else str(v))


def _cmd_demo(args: argparse.Namespace) -> int:
    from scenarios.demo import demo

    policy = None
    name = "direct"
    if args.agent != "direct":
        from scenarios.training import load_policy  # the DQN agent (trained by this code)

        policy = load_policy(args.agent, args.scenario)
        name = args.agent
        import torch

        # One decision a second needs no second thread, and the bridge needs the other core:
        # on the loaded 2-core development machine one thread acted in 56 ms (median, worst
        # 87 ms) where two took 117 ms (worst 474 ms, two simulated seconds at x4).
        torch.set_num_threads(1)
    result = demo(args.scenario, args.episodes, args.out, args.speed, policy, name,
                  args.max_time, lockstep=not args.free_running)
    emit_json({k: v for k, v in result.items() if k != "results"}, print_it=args.json)
    return 0


DEMO_BLOCK = 100_000
"""Reset seeds and episode ids per ``train --demos`` (each its own block)."""


def _cmd_train(argv: list[str]) -> int:
    from agents.train import TrainConfig, main_train, with_overrides
    from scenarios.training import (
        expert_demonstrations,
        make_env,
        resolve_source,
        thesis_overrides,
    )

    # --from pretrained:NAME: the shipped policy's weights (a shipped export has no replay).
    argv = [resolve_source(a) if a.startswith("pretrained:") else a for a in argv]

    # DQfD from the discrete pursuit expert: --demos EPISODES[@SCENARIO], repeatable (the
    # training scenario when no @SCENARIO is given).
    demos: list[tuple[int, str | None]] = []
    while "--demos" in argv:
        i = argv.index("--demos")
        spec = argv[i + 1] if i + 1 < len(argv) else ""
        count, _, preset = spec.partition("@")
        try:
            n = int(count)
        except ValueError:
            n = 0
        if not 0 < n < DEMO_BLOCK:
            print(f"train: --demos needs a number of expert episodes (1 to {DEMO_BLOCK - 1}) "
                  f"[@SCENARIO], not {spec!r}", file=sys.stderr)
            return 2
        demos.append((n, preset or None))
        del argv[i:i + 2]
    tlogs = []
    while "--demo-tlog" in argv:  # DQfD from recorded sessions (a person at a GCS, agents)
        i = argv.index("--demo-tlog")
        if i + 1 >= len(argv):
            print("train: --demo-tlog needs a .tlog path", file=sys.stderr)
            return 2
        tlogs.append(argv[i + 1])
        del argv[i:i + 2]
    scenario = next((a for a in argv if not a.startswith("-")), None)
    base = TrainConfig()
    if scenario is not None:
        base = with_overrides(base, thesis_overrides(scenario))
        source_preset = _transfer_from(scenario)
        if source_preset and _option(argv, "--from") is None \
                and _option(argv, "--transfer.from_run") is None:
            print(f"train: {scenario} starts from a run of {source_preset} in the thesis (its "
                  f"[train] transfer_from); without --from RUN it trains from scratch "
                  f"(`counterdrone sweep` chains the two)", file=sys.stderr)
    parts = []
    if len(demos) >= 10:
        print("train: at most 9 --demos", file=sys.stderr)
        return 2
    if any(other is not None for _, other in demos) and scenario is not None:
        # Demonstrations of another preset must be observations of the training env's shape.
        wanted = _observation_shapes(make_env, scenario)
        for n, other in demos:
            got = None if other is None else _observation_shapes(make_env, other)
            if got is not None and got != wanted:
                print(f"train: --demos {n}@{other}: its observations {got} differ from "
                      f"{scenario}'s {wanted}", file=sys.stderr)
                return 2
    for k, (n, other) in enumerate(demos):
        source = other or scenario
        if source is None:
            print("train: --demos needs a training scenario or @SCENARIO", file=sys.stderr)
            return 2
        # Each --demos its own block of reset seeds and episode ids: no two share an episode.
        try:
            parts.append(expert_demonstrations(source, n, seed=5_000_000 + DEMO_BLOCK * k,
                                               first_episode_id=-1_000_000 + DEMO_BLOCK * k,
                                               base=_option(argv, "--from")))
        except ValueError as exc:
            print(f"train: --demos: {exc}", file=sys.stderr)
            return 2
    if tlogs:
        from scenarios.tlog_demos import tlog_demonstrations

        parts.extend(tlog_demonstrations(p, episode_id=-3_000_000 - k)
                     for k, p in enumerate(tlogs))
    demonstrations = None
    if parts:
        from agents.replay import Transitions

        demonstrations = Transitions.concat(parts)
    return main_train(argv, make_env, base, demonstrations)


def _transfer_from(scenario: str) -> str | None:
    """The preset a scenario's ``[train]`` table transfers from (None: none, or not a preset)."""
    from scenarios.sweep import preset_transfer_from

    try:
        return preset_transfer_from(scenario)
    except (FileNotFoundError, KeyError, ValueError):
        return None  # main_train names the unknown scenario


def _option(argv: list[str], name: str) -> str | None:
    """The value of ``name VALUE`` or ``name=VALUE`` in argv, else None."""
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(name + "="):
            return a[len(name) + 1:]
    return None


def _observation_shapes(make_env: Any, scenario: str) -> dict[str, tuple[int, ...]]:
    env = make_env(scenario)
    try:
        return {k: tuple(v.shape) for k, v in env.observation_space.spaces.items()}
    finally:
        env.close()


def _cmd_evaluate(argv: list[str]) -> int:
    from agents.train import main_evaluate
    from scenarios.training import make_env, resolve_source, source_label

    argv = [resolve_source(a) if a.startswith("pretrained:") else a for a in argv]
    return main_evaluate(argv, make_env, label=source_label)


def build_detector_parser() -> argparse.ArgumentParser:
    """``counterdrone detector (dataset|train|evaluate)``: options generated from
    DatasetConfig and DetectorTrainConfig."""
    from agents.train import add_config_arguments
    from detection.dataset import DatasetConfig
    from detection.train import DetectorTrainConfig

    parser = argparse.ArgumentParser(
        prog="counterdrone detector",
        description="The drone detector of thesis Appendix A: synthetic auto-labelled "
                    "images, training, evaluation.")
    sub = parser.add_subparsers(dest="action", required=True)
    p = sub.add_parser("dataset", help="render an auto-labelled dataset folder")
    p.add_argument("out", type=Path, help="new dataset folder")
    add_config_arguments(p, DatasetConfig)
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p = sub.add_parser("train", help="train on a dataset folder, keep the best mAP@0.5")
    p.add_argument("train_dir", type=Path, help="training dataset folder")
    p.add_argument("val_dir", type=Path, help="validation dataset folder")
    p.add_argument("--out", type=Path, required=True, help="run folder (detector.pt, ...)")
    add_config_arguments(p, DetectorTrainConfig)
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p = sub.add_parser("evaluate", help="Table A-3 metrics and mAP@0.5 on a dataset folder")
    p.add_argument("detector", help="detector checkpoint, or 'pretrained' (the shipped one)")
    p.add_argument("data", type=Path, help="dataset folder")
    p.add_argument("--score_threshold", type=float, default=None,
                   help="score a detection needs (default: the checkpoint's)")
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    return parser


def _cmd_detector(argv: list[str]) -> int:
    from agents.train import config_overrides, with_overrides

    args = build_detector_parser().parse_args(argv)
    try:
        if args.action == "dataset":
            from detection.dataset import DatasetConfig, write_dataset

            given = config_overrides(vars(args), DatasetConfig)
            summary = write_dataset(args.out, with_overrides(DatasetConfig(), given))
            result: dict[str, Any] = {"out": str(args.out), **summary["counts"]}
            if not args.json:
                print(f"{args.out}: {result['images']} images, {result['with_drone']} with a "
                      f"drone, {result['boxes']} boxes")
        elif args.action == "train":
            from detection.train import DetectorTrainConfig, train_detector

            given = config_overrides(vars(args), DetectorTrainConfig)
            cfg = with_overrides(DetectorTrainConfig(), given)
            result = train_detector(args.train_dir, args.val_dir, args.out, cfg,
                                    log=(lambda m: print(m, file=sys.stderr)) if args.json
                                    else print)
        else:
            from detection.dataset import load_dataset
            from detection.model import load_detector
            from detection.train import evaluate_detector

            det = load_detector(None if args.detector == "pretrained" else args.detector)
            if args.score_threshold is not None:
                if not 0.0 < args.score_threshold < 1.0:
                    raise ValueError(f"--score_threshold {args.score_threshold} outside (0, 1)")
                det.score_threshold = args.score_threshold
            result = evaluate_detector(det, load_dataset(args.data))
            if not args.json:
                print(", ".join(f"{k} {result[k]:.3f}" if isinstance(result[k], float)
                                else f"{k} {result[k]}" for k in
                                ("images", "TP", "TN", "FP", "FN", "accuracy", "precision",
                                 "recall", "f1", "map50")))
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        raise SystemExit(f"counterdrone detector {args.action}: {exc}") from None
    emit_json(result, print_it=args.json)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from scenarios.compare import DEFAULT_DRL_3D  # light: the thesis' rows and the defaults

    parser = argparse.ArgumentParser(
        prog="counterdrone",
        description="Counter-drone research simulator: JSBSim F450 + PX4-style autopilot.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("validate-flight",
                       help="fly the flight-response validation and print its figures")
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR",
                   help="write PNG plots of each manoeuvre (setpoint vs response) to DIR")
    p.add_argument("--json-out", type=Path, default=None, metavar="FILE",
                   help="also write the JSON figures to FILE")
    p.add_argument("--wind", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("N", "E", "D"), help="steady wind (air velocity, NED m/s)")
    p.add_argument("--turbulence", type=int, default=0, choices=range(8), metavar="0-7",
                   help="Dryden turbulence severity (3 light, 4 moderate, 6 severe)")
    p.add_argument("--seed", type=int, default=0, help="turbulence seed")
    p.add_argument("--sensors", default="ideal", metavar="PROFILE",
                   help="sensor profile of the vehicle's navigation (default ideal: truth)")
    p.add_argument("--hover-s", type=float, default=30.0, metavar="S",
                   help="length of the OFFBOARD position-hold hover, s (> 0; default 30)")
    p.set_defaults(func=_cmd_validate_flight)

    p = sub.add_parser("bridge", help="run a scenario in real time with its MAVLink endpoint")
    p.add_argument("--scenario", default="hover",
                   help="scenario: hover (built in) or a preset name / .toml path")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall-clock second (default 1)")
    p.add_argument("--mavlink", action="append", metavar="URL",
                   help="udpout:HOST:PORT (send to a listening client) or udpin:HOST:PORT "
                   "(listen); repeatable; default udpout:127.0.0.1:14540 and :14550; "
                   "URL,PROFILE picks PX4's link mode (gcs, gcs_sitl, onboard, "
                   "onboard_low_bandwidth, quiet; default onboard on 14540, else gcs)")
    p.add_argument("--tlog", type=Path, default=None, help="write every frame to this .tlog")
    p.add_argument("--signing-key", default=None, metavar="HEX",
                   help="32-byte MAVLink 2 signing key (64 hex digits): unsigned frames are "
                   "rejected")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after this much simulated time")
    p.add_argument("--seed", type=int, default=0, help="simulation seed")
    p.add_argument("--world", default=None, metavar="URL",
                   help="udpout:HOST:PORT for the world channel (learner camera + other "
                   "drones; format in sim_bridge/world_channel.py)")
    p.add_argument("--world-hz", type=float, default=10.0, help="world-channel frame rate")
    p.add_argument("--until-event", action="store_true",
                   help="stop at the learner's first catch, collision or geofence event")
    p.add_argument("--sensors", default=None, metavar="PROFILE",
                   help="the learner's sensor profile (ideal, sih, gps, rtk; default: the "
                   "scenario's, ideal for hover)")
    p.add_argument("--lockstep", action="store_true",
                   help="lockstep with the agent: the clock starts at a client's heartbeat and "
                   "stands still after each world frame until a setpoint answers it")
    p.add_argument("--json", action="store_true", help="print one JSON summary as last line")
    p.set_defaults(func=_cmd_bridge)

    p = sub.add_parser("pilot", help="a human pilot's station: first-person video, HUD and "
                       "gamepad/RC/keyboard sticks in the browser, timed episodes")
    p.add_argument("--scenario", default="thesis/ch7-3d-stationary",
                   help="preset name or .toml path with a world (default "
                   "thesis/ch7-3d-stationary)")
    p.add_argument("--pilot", default="pilot", help="the pilot's name (episodes, scoreboard)")
    p.add_argument("--mode", default="stabilized",
                   choices=("stabilized", "altctl", "posctl", "acro"),
                   help="flight mode of each episode (default stabilized: the thesis' pilots, "
                   "no altitude hold)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1; any other needs the token "
                   "printed in the URL)")
    p.add_argument("--port", type=int, default=8765, help="HTTP port (default 8765)")
    p.add_argument("--open", action="store_true", help="open the station in a browser")
    p.add_argument("--video", default=None, metavar="udp://HOST:PORT",
                   help="also send the camera as H.264 RTP (QGroundControl: udp://127.0.0.1:"
                   "5600), with a MAVLink camera component for QGC's discovery")
    p.add_argument("--mavlink", action="append", metavar="URL",
                   help="further MAVLink links of the vehicle (default udpout:127.0.0.1:14550, "
                   "QGroundControl's)")
    p.add_argument("--out", "--tlog", type=Path, default=Path("out/pilot"), metavar="DIR",
                   help="episode .tlog / .json files and scoreboards (default out/pilot)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall-clock second (default 1)")
    p.add_argument("--fps", type=float, default=25.0, help="camera frames per second")
    p.add_argument("--camera", default=None, metavar="WxH",
                   help="a larger pilot camera, e.g. 640x360 (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 1 (k: seed + k - 1)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="episode time limit, s (default: the scenario's max_steps)")
    p.add_argument("--sensors", default=None, metavar="PROFILE",
                   help="the learner's sensor profile (default: the scenario's)")
    p.set_defaults(func=_cmd_pilot)

    p = sub.add_parser("compare", help="thesis Tables VII-3 / VII-4: DRL agents, scripted "
                       "pilots and the recorded human pilots beside the thesis' rows")
    p.add_argument("--episodes", type=int, default=100, help="episodes per method and preset")
    p.add_argument("--methods", default="drl-2d,drl-3d,direct,pronav,human",
                   help="comma-separated: drl-2d, drl-3d, direct, pronav, human")
    p.add_argument("--drl-3d", default=DEFAULT_DRL_3D, metavar="SOURCE",
                   help=f"DRL-3D checkpoint or run (default {DEFAULT_DRL_3D})")
    p.add_argument("--drl-2d", default=None, metavar="RUN",
                   help="DRL-2D checkpoint or run (none shipped: the row is skipped without)")
    p.add_argument("--pilots", type=Path, default=Path("out/pilot"), metavar="DIR",
                   help="the pilot station's episode folders (default out/pilot)")
    p.add_argument("--out", type=Path, default=Path("out/compare"), metavar="DIR",
                   help="compare.md and time_to_catch.png (default out/compare)")
    p.add_argument("--seed", type=int, default=0, help="episode seeds seed, seed + 1, ...")
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("replay", help="re-simulate a .tlog's incoming commands in lockstep")
    p.add_argument("tlog", type=Path, help="the .tlog to replay")
    p.add_argument("--scenario", default=None,
                   help="scenario (default: the one the tlog names, else hover)")
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.set_defaults(func=_cmd_replay)
    p = sub.add_parser("render", help="render a scenario's cameras and top-down map")
    p.add_argument("--scenario", required=True, help="preset name or .toml path")
    p.add_argument("--out", required=True, type=Path, metavar="DIR")
    p.add_argument("--seed", type=int, default=None, help="world seed (default: scenario's)")
    p.add_argument("--frames", type=int, default=30, help="frames timed for render_ms")
    p.add_argument("--settle", type=float, default=0.5, help="simulated seconds before render")
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser("baseline", help="fly a scripted pilot (direct, pronav) and score it")
    p.add_argument("pilot", choices=["direct", "pronav"])
    p.add_argument("--scenario", required=True, help="preset name or .toml path")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--speed", type=float, default=3.0, help="pursuit speed, m/s (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sensors", default=None,
                   help="the pursuer's sensor profile (ideal, sih, gps, rtk; default: the "
                   "scenario's)")
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.add_argument("--out", default=None, metavar="FILE.json",
                   help="also write the result to this JSON file (an input of `report`)")
    p.set_defaults(func=_cmd_baseline)

    p = sub.add_parser("bench", help="environment throughput benchmark")
    p.add_argument("--steps", type=int, default=30, help="env steps per measurement")
    p.add_argument("--vector-steps", type=int, default=20, help="steps of the 2-process test")
    p.add_argument("--env", action="append",
                   choices=["Navigation", "Counter2D", "Counter3D", "Counter3D+detector",
                            "Counter3D+sensors"],
                   help="only these environments (repeatable)")
    p.add_argument("--learner", action="store_true",
                   help="benchmark the learner instead: gradient steps per second of the fp32 "
                   "reference and the default path on the Model-1 network, in one run")
    p.add_argument("--learner-steps", type=int, default=10,
                   help="gradient steps per round and path (--learner)")
    p.add_argument("--rounds", type=int, default=5,
                   help="rounds, the two paths alternating (--learner)")
    # bench.LEARNER_PROCESSES, not imported: the parser loads no numpy
    p.add_argument("--learner-processes", type=int, default=3,
                   help="fresh reference + default process pairs, one after the other; the "
                   "rates are the median over the pairs (--learner)")
    p.add_argument("--station", action="store_true",
                   help="benchmark the pilot station instead: stick-to-endpoint and "
                   "frame-to-page latency with a real Chromium (median, p95)")
    p.add_argument("--station-changes", type=int, default=100,
                   help="stick changes measured (--station)")
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.set_defaults(func=_cmd_bench)

    sub.add_parser("train", help="train a DQN-family agent: train SCENARIO --out runs/NAME "
                   "[--steps N] [--from RUN] [--demos N[@SCENARIO] ...] "
                   "[--demo-tlog PATH ...] (see train --help)", add_help=False)
    sub.add_parser("detector", help="drone detector: detector (dataset|train|evaluate) ...")
    sub.add_parser("evaluate", help="greedy evaluation: evaluate (RUN|CHECKPOINT|pretrained:"
                   "NAME) --episodes N [--scenario S] --json", add_help=False)

    p = sub.add_parser("demo", help="bridge + agent over UDP: fly episodes, print the outcome")
    p.add_argument("--scenario", default="thesis/ch6-model1")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--agent", default="direct",
                   help="direct, a run directory, a checkpoint or pretrained:NAME")
    p.add_argument("--speed", type=float, default=4.0, help="bridge speed (x real time)")
    p.add_argument("--max-time", type=float, default=60.0, help="episode limit, simulated s")
    p.add_argument("--free-running", action="store_true",
                   help="run the bridge free instead of in lockstep with the agent (the agent "
                   "then answers each world frame as fast as it can)")
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("transfer-metrics",
                       help="jump-start, time to threshold, asymptote of a transfer run")
    p.add_argument("scratch", help="run folder trained from scratch")
    p.add_argument("transfer", help="run folder started by transfer")
    p.add_argument("--window", type=int, default=20,
                   help="episodes in the training curve's moving mean (default 20)")
    p.add_argument("--threshold", type=float, default=100.0,
                   help="training-curve level of the time to threshold (default 100)")
    p.add_argument("--success", type=float, default=0.8,
                   help="evaluation success rate of the evaluation time to threshold")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_transfer_metrics)
    p = sub.add_parser("sweep", help="training sweep on Ray: SWEEP.toml, or --scenario/--seeds")
    p.add_argument("file", nargs="?", default=None, help="sweep file (scenarios/sweeps/*.toml)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address (default: RAY_ADDRESS, else a local Ray)")
    p.add_argument("--num-cpus", type=int, default=None,
                   help="CPUs of the local Ray (default: all of this machine's)")
    p.add_argument("--scenario", nargs="+", default=None, help="inline sweep: scenarios")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="inline sweep: seeds")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="inline sweep: a `counterdrone train` option for every run")
    p.add_argument("--out", default=None, help="inline sweep: its folder")
    p.add_argument("--episodes", type=int, default=20,
                   help="inline sweep: greedy test episodes per run (default 20)")
    p.add_argument("--cpus-per-run", type=int, default=1, help="inline sweep: CPUs per run")
    p.add_argument("--plan", action="store_true",
                   help="list the runs (order, steps, what is on disk) and start nothing")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.set_defaults(func=_cmd_sweep)
    p = sub.add_parser("report", help="figures and thesis tables of training runs / sweeps")
    p.add_argument("runs", nargs="+", help="run folders, sweep folders or greedy tests "
                   "(`evaluate --out` files, or folders of them)")
    p.add_argument("--out", required=True, help="folder for the figures and tables")
    p.add_argument("--watch", type=float, default=None, metavar="SECONDS",
                   help="redraw every SECONDS until interrupted (a live training view)")
    p.add_argument("--json", action="store_true", help="print the report's index as JSON")
    p.set_defaults(func=_cmd_report)
    p = sub.add_parser("scenarios", help="list the scenario presets")
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.set_defaults(func=_cmd_scenarios)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # train / evaluate parse their own (generated) options: every TrainConfig field.
    if argv and argv[0] == "train":
        return _cmd_train(argv[1:])
    if argv and argv[0] == "evaluate":
        return _cmd_evaluate(argv[1:])
    if argv and argv[0] == "detector":
        return _cmd_detector(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
