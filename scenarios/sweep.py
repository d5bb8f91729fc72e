"""Training sweeps on Ray: scenarios x seeds x variants, one Ray task per run.

A sweep file (TOML)::

    name = "ch6-quick"                 # the sweep's name (default: the file's stem)
    out = "runs/sweeps/ch6-quick"      # where the runs go (default: runs/sweeps/NAME)
    scenarios = ["thesis/ch6-model1"]  # presets or .toml paths
    seeds = [0, 1]
    steps = 5000                       # optional: every run this long, its preset's annealing
                                       # and beta scaled to the thesis' ratio (see scaled_steps)
    cpus_per_run = 1                   # Ray CPUs per run; also the run's torch threads
    max_retries = 2                    # a run whose worker dies is started again (resumed)
    transfer = true                    # runs whose preset names a transfer_from start from
                                       # that preset's run of the same seed (see below)

    [set]                              # any `counterdrone train` option, for every run
    total_steps = 300

    [[variant]]                        # optional: runs of each scenario and seed per variant
    name = "fp32"
    set = {"dqn.precision" = "fp32"}

    [evaluation]                       # greedy test of each finished run's best checkpoint
    episodes = 20
    scenarios = []                     # default: the run's own scenario

Each run trains exactly as ``counterdrone train SCENARIO --out DIR`` with the preset's
``[train]`` table, then ``steps`` (scaled), then the sweep's ``[set]``, then the variant's
``set`` (later wins), and its folder is that of ``counterdrone train`` plus ``sweep-run.json``
(status, evaluation).

Transfer: a preset whose ``[train]`` table names ``transfer_from`` (the thesis' Chapter V
cases 1.2, 1.4 and 2.2 start from the Baseline's weights, the last layer frozen) starts from the
run of that preset with the same seed and variant in this sweep: Ray starts it when that run
has finished, and it loads that run's best checkpoint (``transfer.from_run``). The source must
be one of the sweep's scenarios, else the sweep is refused naming both; ``transfer = false``
trains such presets from scratch, and a ``transfer.from_run`` in ``[set]`` or a variant names
the source outright. Running a sweep again skips finished runs (same settings) and resumes
unfinished ones from their last checkpoint (``agents.train.train`` resumes a folder it finds
one in); a run whose settings changed is refused, naming it. Everything is checked before Ray
starts: unknown keys, unknown scenarios, options TrainConfig does not have, an empty grid.

Ray: ``ray.init()`` on this machine (``num_cpus`` from ``--num-cpus``, default all), or the
cluster at ``--address`` / ``RAY_ADDRESS`` (started with ``ray start --head``); runs are Ray Core
tasks with ``num_cpus = cpus_per_run`` and ``max_retries`` (Ray retries a task whose worker
process died). Workers import the project as the driver does: start them from the same
environment (the ``scale`` extra installs Ray).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

SWEEP_KEYS = {"name", "out", "scenarios", "seeds", "steps", "cpus_per_run", "max_retries",
              "transfer", "set", "variant", "evaluation"}
VARIANT_KEYS = {"name", "set"}
EVALUATION_KEYS = {"episodes", "scenarios"}
RUN_FILE = "sweep-run.json"
SUMMARY_FILE = "summary.json"


class SweepError(ValueError):
    """A sweep that cannot run; the message names the file and key."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a sweep."""

    name: str
    """Folder name inside the sweep's ``out``: SCENARIO-TAIL-sSEED[-VARIANT]."""
    scenario: str
    seed: int
    variant: str
    overrides: dict[str, Any]
    """TrainConfig overrides (dotted names) on top of the preset's ``[train]`` table."""
    out_dir: str
    eval_episodes: int
    eval_scenarios: tuple[str, ...]
    threads: int
    source: str | None = None
    """Name of the run of this sweep this one transfers from (it starts when that finished)."""


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A parsed sweep: its runs and its Ray settings."""

    name: str
    out: Path
    runs: tuple[RunSpec, ...]
    cpus_per_run: int
    max_retries: int


def _train_fields() -> dict[str, Any]:
    """Every dotted TrainConfig option and its default (nested configs flattened)."""
    from agents.train import TrainConfig

    out: dict[str, Any] = {}

    def walk(obj: Any, prefix: str) -> None:
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, f"{prefix}{f.name}.")
            else:
                out[f"{prefix}{f.name}"] = value
    walk(TrainConfig(), "")
    return out


def _check_overrides(overrides: Mapping[str, Any], where: str) -> dict[str, Any]:
    known = _train_fields()
    out = {}
    for key, value in overrides.items():
        if key in ("scenario", "seed"):
            raise SweepError(f"{where}: key {key!r}: set it with the sweep's "
                             f"{'scenarios' if key == 'scenario' else 'seeds'} list")
        if key not in known:
            raise SweepError(f"{where}: key {key!r}: not a `counterdrone train` option")
        default = known[key]
        if isinstance(value, list):
            value = tuple(value)
        if isinstance(default, bool) and not isinstance(value, bool):
            raise SweepError(f"{where}: key {key!r}: expected true or false, got {value!r}")
        if isinstance(default, int) and not isinstance(default, bool) \
                and not (isinstance(value, int) and not isinstance(value, bool)):
            raise SweepError(f"{where}: key {key!r}: expected an integer, got {value!r}")
        if isinstance(default, float) and not isinstance(value, int | float):
            raise SweepError(f"{where}: key {key!r}: expected a number, got {value!r}")
        out[key] = float(value) if isinstance(default, float) else value
    return out


def scaled_steps(scenario: str, steps: int) -> dict[str, Any]:
    """TrainConfig overrides that shorten (or lengthen) a preset's thesis run to ``steps``: the
    replay's beta over the whole run, the exploration annealing in the thesis' ratio of
    annealing to training steps (Model-7's annealing, longer than its run, stays longer)."""
    from scenarios.presets import resolve

    train = resolve(scenario).extra.get("train", {})
    out: dict[str, Any] = {"total_steps": steps, "replay.beta_steps": steps}
    if "steps" in train and "annealing_steps" in train:
        out["epsilon.anneal_steps"] = max(1, round(
            int(train["annealing_steps"]) * steps / int(train["steps"])))
    return out


def parse_value(text: str) -> Any:
    """A ``--set KEY=VALUE`` value: a TOML literal (3, 1e-3, true, "fp32", [1, 2]) or, when it
    is none, the text itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _run_name(scenario: str, seed: int, variant: str) -> str:
    tail = Path(scenario).stem if scenario.endswith(".toml") else scenario.split("/")[-1]
    return f"{tail}-s{seed}" + (f"-{variant}" if variant else "")


def build_sweep(data: Mapping[str, Any], src: str, base_dir: Path | None = None) -> Sweep:
    """A Sweep from a sweep table (a parsed file, or the inline options); SweepError names the
    key of anything wrong before any run starts."""
    from scenarios.presets import resolve

    unknown = set(data) - SWEEP_KEYS
    if unknown:
        raise SweepError(f"{src}: key {sorted(unknown)[0]!r} unknown "
                         f"(known: {', '.join(sorted(SWEEP_KEYS))})")
    name = str(data.get("name") or Path(src).stem)
    scenarios = data.get("scenarios")
    if not isinstance(scenarios, list) or not scenarios:
        raise SweepError(f"{src}: key 'scenarios': a non-empty list of presets is needed")
    for sc in scenarios:
        try:
            resolve(str(sc))
        except (FileNotFoundError, KeyError, ValueError) as exc:
            raise SweepError(f"{src}: key 'scenarios': {sc!r}: {exc}") from None
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise SweepError(f"{src}: key 'seeds': a non-empty list of integers >= 0 is needed")
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"{src}: key 'seeds': {seeds} repeats a seed")
    cpus = data.get("cpus_per_run", 1)
    retries = data.get("max_retries", 2)
    for key, v, lo in (("cpus_per_run", cpus, 1), ("max_retries", retries, 0)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise SweepError(f"{src}: key {key!r}: an integer >= {lo} is needed, got {v!r}")
    steps = data.get("steps")
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool)
                              or steps < 1):
        raise SweepError(f"{src}: key 'steps': an integer >= 1 is needed, got {steps!r}")
    common = _check_overrides(data.get("set", {}), f"{src}: [set]")
    variants = data.get("variant", [{"name": ""}])
    if not isinstance(variants, list) or not variants:
        raise SweepError(f"{src}: key 'variant': a list of tables is needed")
    parsed_variants = []
    for i, v in enumerate(variants):
        if not isinstance(v, dict):
            raise SweepError(f"{src}: key 'variant[{i}]': a table is needed")
        bad = set(v) - VARIANT_KEYS
        if bad:
            raise SweepError(f"{src}: key 'variant[{i}].{sorted(bad)[0]}' unknown "
                             f"(known: name, set)")
        vname = str(v.get("name", ""))
        if len(variants) > 1 and not vname:
            raise SweepError(f"{src}: key 'variant[{i}].name': variants need names")
        parsed_variants.append((vname, _check_overrides(v.get("set", {}),
                                                        f"{src}: variant[{i}].set")))
    ev = data.get("evaluation", {})
    bad = set(ev) - EVALUATION_KEYS
    if bad:
        raise SweepError(f"{src}: key 'evaluation.{sorted(bad)[0]}' unknown "
                         f"(known: episodes, scenarios)")
    episodes = ev.get("episodes", 20)
    if not isinstance(episodes, int) or isinstance(episodes, bool) or episodes < 0:
        raise SweepError(f"{src}: key 'evaluation.episodes': an integer >= 0 is needed")
    eval_scenarios = tuple(str(s) for s in ev.get("scenarios", []))
    for sc in eval_scenarios:
        try:
            resolve(sc)
        except (FileNotFoundError, KeyError, ValueError) as exc:
            raise SweepError(f"{src}: key 'evaluation.scenarios': {sc!r}: {exc}") from None
    transfer = data.get("transfer", True)
    if not isinstance(transfer, bool):
        raise SweepError(f"{src}: key 'transfer': true or false, got {transfer!r}")
    named = "transfer.from_run" in common or all(
        "transfer.from_run" in vset for _, vset in parsed_variants)
    sources = {} if not transfer or named else _transfer_sources(
        [str(sc) for sc in scenarios], src)
    root = base_dir or Path.cwd()
    out = Path(data.get("out") or Path("runs") / "sweeps" / name)
    out = out if out.is_absolute() else root / out
    runs = []
    for sc in scenarios:
        scaled = {} if steps is None else scaled_steps(str(sc), steps)
        for seed in seeds:
            for vname, vset in parsed_variants:
                rname = _run_name(str(sc), seed, vname)
                overrides = {**scaled, **common, **vset, "seed": seed, "torch_threads": cpus,
                             "progress": False}
                source = None
                if str(sc) in sources and "transfer.from_run" not in overrides:
                    source = _run_name(sources[str(sc)], seed, vname)
                    overrides["transfer.from_run"] = str(out / source)
                runs.append(RunSpec(
                    name=rname, scenario=str(sc), seed=seed, variant=vname,
                    overrides=overrides, out_dir=str(out / rname), eval_episodes=episodes,
                    eval_scenarios=eval_scenarios, threads=cpus, source=source))
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise SweepError(f"{src}: two runs would share the folder {dup!r}")
    return Sweep(name=name, out=out, runs=tuple(runs), cpus_per_run=cpus,
                 max_retries=retries)


def preset_transfer_from(scenario: str) -> str | None:
    """The preset a scenario's ``[train]`` table transfers from (its ``transfer_from``), or
    None; the scenario's resolve errors pass through."""
    from scenarios.presets import resolve

    source = resolve(scenario).extra.get("train", {}).get("transfer_from")
    return str(source) if source else None


def _transfer_sources(scenarios: list[str], src: str) -> dict[str, str]:
    """For each listed scenario whose preset names a ``transfer_from``, the listed scenario it
    transfers from; SweepError where that preset is not listed, or the chain loops."""
    from scenarios.presets import resolve

    listed = {resolve(sc).name: sc for sc in scenarios}
    out: dict[str, str] = {}
    for sc in scenarios:
        source = preset_transfer_from(sc)
        if not source:
            continue
        if source not in listed:
            raise SweepError(
                f"{src}: key 'scenarios': {sc!r} transfers from {source!r} (its preset's "
                f"[train] transfer_from): list {source!r} too, set transfer.from_run, or set "
                f"transfer = false to train it from scratch")
        out[sc] = listed[source]
    for start in out:
        seen, cur = {start}, out.get(start)
        while cur is not None:
            if cur in seen:
                raise SweepError(f"{src}: key 'scenarios': the transfer_from chain through "
                                 f"{cur!r} loops")
            seen.add(cur)
            cur = out.get(cur)
    return out


def _in_dependency_order(runs: Sequence[RunSpec]) -> list[RunSpec]:
    """The runs, each after the run it transfers from (otherwise in the sweep's order)."""
    by_name = {r.name: r for r in runs}
    done: dict[str, RunSpec] = {}

    def visit(r: RunSpec) -> None:
        if r.name in done:
            return
        if r.source is not None:
            visit(by_name[r.source])
        done[r.name] = r
    for r in runs:
        visit(r)
    return list(done.values())


def load_sweep(path: str | Path) -> Sweep:
    """A sweep file; relative ``out`` paths are taken from the current directory."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise SweepError(f"{p}: no such sweep file") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{p}: not valid TOML: {exc}") from None
    return build_sweep(data, str(p))


# -- one run (a Ray task) ----------------------------------------------------------------------
def run_config(spec: RunSpec) -> Any:
    """The TrainConfig of a run: the preset's ``[train]`` table, then the sweep's overrides."""
    from agents.train import TrainConfig, with_overrides
    from scenarios.training import thesis_overrides

    base = with_overrides(TrainConfig(), thesis_overrides(spec.scenario))
    return with_overrides(base, {**spec.overrides, "scenario": spec.scenario})


def _status_of(out_dir: Path, settings: dict[str, Any]) -> str:
    """finished / resumed / new for a run folder with these settings; raises if the folder
    holds another run."""
    marker = out_dir / RUN_FILE
    if marker.is_file():
        saved = json.loads(marker.read_text())
        if saved.get("settings") != settings:
            raise SweepError(f"{out_dir}: holds a run with other settings "
                             f"({RUN_FILE}); remove it or change the sweep's out")
        if saved.get("status") == "finished":
            return "finished"
    return "resumed" if (out_dir / "checkpoints" / "last.pt").is_file() else "new"


def _settings(spec: RunSpec) -> dict[str, Any]:
    return {"scenario": spec.scenario, "seed": spec.seed, "variant": spec.variant,
            "overrides": {k: list(v) if isinstance(v, tuple) else v
                          for k, v in sorted(spec.overrides.items())},
            "evaluation": {"episodes": spec.eval_episodes,
                           "scenarios": list(spec.eval_scenarios)}}


def execute_run(spec: RunSpec, *after: Any) -> dict[str, Any]:
    """Train (or resume) one run and test its best checkpoint; returns its summary row. This is
    the body of the Ray task; it also runs in-process (tests, a single machine). ``after``:
    the rows of the runs it waits for (its transfer source), passed so that Ray starts it once
    they are done; not read."""
    del after
    import torch

    from agents.checkpoint import atomic_write_json
    from agents.train import evaluate, load_agent, train
    from scenarios.training import make_env

    torch.set_num_threads(spec.threads)
    out = Path(spec.out_dir)
    settings = _settings(spec)
    before = _status_of(out, settings)
    if before == "finished":
        saved = json.loads((out / RUN_FILE).read_text())
        return {**saved["row"], "status": "skipped"}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / RUN_FILE, {"status": "running", "settings": settings})
    config = run_config(spec)
    result = train(lambda: make_env(spec.scenario), config, out)
    evaluation: dict[str, Any] = {}
    if spec.eval_episodes:
        for sc in spec.eval_scenarios or (spec.scenario,):
            env = make_env(sc)
            try:
                agent, payload = load_agent(out, env.observation_space, env.action_space)
                outcomes = tuple(payload["config"].get("success_outcomes", ("caught", "goal")))
                evaluation[sc] = evaluate(agent, env, spec.eval_episodes,
                                          int(payload["config"].get("eval_seed", 1_000_000)),
                                          outcomes)
            finally:
                env.close()
    main = evaluation.get(spec.eval_scenarios[0] if spec.eval_scenarios else spec.scenario)
    row = {"name": spec.name, "dir": str(out), "scenario": spec.scenario, "seed": spec.seed,
           "variant": spec.variant, "from": spec.source, "steps": result.steps,
           "wall_time_s": round(result.wall_time_s, 3),
           "evaluation": _short(main) if main is not None else None,
           "evaluations": {k: _short(v) for k, v in evaluation.items()}}
    atomic_write_json(out / RUN_FILE, {"status": "finished", "settings": settings,
                                       "row": row, "evaluation_full": evaluation})
    return {**row, "status": "resumed" if before == "resumed" else "finished"}


def _short(ev: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("episodes", "success_rate", "mean_return", "mean_steps", "outcomes",
            "crash_categories", "time_to_catch_s")
    return {k: ev[k] for k in keys if k in ev}


def _progress(spec: RunSpec) -> int:
    """The last step the run's metrics.csv records (0 before its first episode)."""
    path = Path(spec.out_dir) / "metrics.csv"
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 400))
            last = fh.read().decode(errors="replace").strip().splitlines()[-1]
        return int(last.split(",")[1])
    except (OSError, IndexError, ValueError):
        return 0


def plan_sweep(sweep: Sweep) -> dict[str, Any]:
    """What ``run_sweep`` would do, without starting Ray or a run: every run in the order it
    can start (a transfer after its source), its training steps, what is on disk (new,
    resumed at step N, finished) and its folder; the steps still to train in all. Raises
    ``SweepError`` where a folder holds another run, as ``run_sweep`` would."""
    runs: list[dict[str, Any]] = []
    for spec in _in_dependency_order(sweep.runs):
        status = _status_of(Path(spec.out_dir), _settings(spec))
        total = int(run_config(spec).total_steps)
        done = total if status == "finished" else _progress(spec) if status == "resumed" else 0
        runs.append({"name": spec.name, "scenario": spec.scenario, "seed": spec.seed,
                     "variant": spec.variant, "from": spec.source, "status": status,
                     "steps": total, "steps_done": done, "dir": spec.out_dir,
                     "evaluation": {"episodes": spec.eval_episodes,
                                    "scenarios": list(spec.eval_scenarios)}})
    return {"sweep": sweep.name, "out": str(sweep.out), "cpus_per_run": sweep.cpus_per_run,
            "runs": runs, "steps": sum(int(r["steps"]) for r in runs),
            "steps_to_train": sum(int(r["steps"]) - int(r["steps_done"]) for r in runs)}


# -- the sweep -------------------------------------------------------------------------------
def run_sweep(sweep: Sweep, address: str | None = None, num_cpus: int | None = None,
              say: Callable[[str], None] = print, poll_s: float = 5.0) -> dict[str, Any]:
    """Run every run of ``sweep`` as a Ray task; returns (and writes to the sweep's folder)
    the summary ``{"engine": "ray", "ray_version", "sweep", "runs": [...]}``."""
    import ray

    sweep.out.mkdir(parents=True, exist_ok=True)
    for spec in sweep.runs:  # a folder with other settings is refused before anything runs
        _status_of(Path(spec.out_dir), _settings(spec))
    address = address or os.environ.get("RAY_ADDRESS") or None
    started_here = not ray.is_initialized()
    if started_here:
        init: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            init["address"] = address
        elif num_cpus is not None:
            init["num_cpus"] = num_cpus
        ray.init(**init)
    try:
        task = ray.remote(execute_run).options(  # type: ignore[attr-defined]
            num_cpus=sweep.cpus_per_run, max_retries=sweep.max_retries)
        refs: dict[str, Any] = {}
        pending = {}
        for spec in _in_dependency_order(sweep.runs):  # a transfer waits for its source
            ref = task.remote(spec, *([refs[spec.source]] if spec.source else []))
            refs[spec.name] = ref
            pending[ref] = spec
        total = {spec.name: int(run_config(spec).total_steps) for spec in sweep.runs}
        rows: dict[str, dict[str, Any]] = {}
        say(f"sweep {sweep.name}: {len(pending)} runs on Ray {ray.__version__}"
            + (f" at {address}" if address else " (local)"))
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=poll_s)
            for ref in done:
                spec = pending.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a failed run is reported, not fatal
                    error = f"{type(exc).__name__}: {exc}".splitlines()[0][:500]
                    if spec.source and rows.get(spec.source, {}).get("status") in (
                            None, "failed"):
                        error = f"its transfer source {spec.source} did not finish ({error})"
                    row = {"name": spec.name, "dir": spec.out_dir, "scenario": spec.scenario,
                           "seed": spec.seed, "variant": spec.variant, "from": spec.source,
                           "status": "failed", "error": error, "evaluation": None}
                rows[spec.name] = row
                ev = row.get("evaluation") or {}
                say(f"  {spec.name}: {row['status']}"
                    + (f", success {ev['success_rate']:.0%}" if "success_rate" in ev else "")
                    + (f" ({row['error']})" if "error" in row else ""))
            if not done:
                say("  " + "; ".join(
                    f"{s.name} waits for {s.source}" if s.source and s.source not in rows
                    else f"{s.name} {_progress(s)}/{total[s.name]}" for s in pending.values()))
        version = ray.__version__
    finally:
        if started_here:
            ray.shutdown()
    summary = {"engine": "ray", "ray_version": version, "sweep": sweep.name,
               "out": str(sweep.out), "runs": [rows[s.name] for s in sweep.runs]}
    from agents.checkpoint import atomic_write_json

    atomic_write_json(sweep.out / SUMMARY_FILE, summary)
    return summary


def inline_sweep(scenarios: Sequence[str], seeds: Sequence[int], sets: Sequence[str],
                 out: str, episodes: int, cpus_per_run: int) -> Sweep:
    """The sweep of ``counterdrone sweep --scenario ... --seeds ... --set K=V --out DIR``."""
    table: dict[str, Any] = {}
    for item in sets:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise SweepError(f"--set {item!r}: expected KEY=VALUE")
        table[key.strip()] = parse_value(value.strip())
    name = Path(out).name
    return build_sweep({"name": name, "out": out, "scenarios": list(scenarios),
                        "seeds": list(seeds), "set": table, "cpus_per_run": cpus_per_run,
                        "evaluation": {"episodes": episodes}}, "counterdrone sweep")

