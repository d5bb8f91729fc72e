"""`counterdrone report`: the thesis' explainability figures of each training run and its tables
from a set of runs, beside the thesis' numbers.

Inputs are run folders as ``counterdrone train`` writes them (``config.json``, ``metrics.csv``,
``rewards.csv``, ``evaluations.csv``; ``sweep-run.json`` when a sweep ran them) or sweep
folders (every run folder inside). Per run, PNG figures (matplotlib, Agg):

- ``reward_per_step.png``: reward of every training step, its 100-step mean and the annealing
  point (thesis Figures IV-5 to IV-7, V-9 to V-15, VI-6 and VI-7);
- ``returns_by_outcome.png``: return of every training episode coloured by its outcome
  (Figures VI-8, VI-9: success, crash, geofence, time-out);
- ``positions.png``: the learner's positions over training, top-down, with the crash
  positions marked (Figures V-21, V-22, VI-10);
- ``crashes_by_category.png``: crashed episodes per obstacle category (Figure V-20);
- ``action_frequencies.png``: how often each action was taken, before and after the
  annealing point (Figure VI-11);
- ``evaluations.png``: the greedy evaluations' success rate and mean return against steps.

For each scenario with two or more runs, ``compare-SCENARIO.png``: the runs side by side (greedy
success rate and the 100-episode mean training return against the step), e.g. the fp32 and
bf16 learners on one seed.

Tables (markdown ``tables.md`` and JSON ``report.json``): per scenario (and sweep variant), over
the seeds: training success (share of successful training episodes, Table VI-4), the last
greedy evaluation of ``evaluations.csv``, and the sweep's test where there is one (Tables IV-3,
V, VI-5, VII-3), mean and spread (population standard deviation), beside the thesis' row of
that preset (``THESIS``); transfer metrics (jump-start, time to threshold, asymptote:
``agents.tl_metrics``) for runs that name the run they transferred from.

Tests (``counterdrone evaluate ... --out FILE.json``: a run's checkpoint or a shipped
``pretrained:NAME`` flown greedily in any preset; ``counterdrone baseline PILOT ... --out``: a
scripted pilot) are inputs too, as the files or folders holding them:
one row each (checkpoint, scenario, sensors) with the thesis' test figure of that preset, so a
table of Chapter VII's three presets or Table IV-3 comes from the tests themselves.
"""

from __future__ import annotations

import csv
import json
import statistics
from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.files import jsonable

SUCCESS = ("caught", "goal")
OUTCOME_COLOURS = {"caught": "tab:green", "goal": "tab:green", "crash": "tab:red",
                   "geofence": "tab:orange", "timeout": "tab:grey"}
MEAN_WINDOW = 100
"""Steps in the moving mean of the reward-per-step figure (the thesis' 100-step mean)."""

THESIS: dict[str, dict[str, Any]] = {
    "thesis/ch4-nav-0drones": {"table": "IV-3", "row": "learner drone only",
                               "test_success_rate": 1.0, "test_mean_return": 172.63},
    "thesis/ch4-nav-1drones": {"table": "IV-3", "row": "with random drone 1",
                               "test_success_rate": 1.0, "test_mean_return": 163.49},
    "thesis/ch4-nav-2drones": {"table": "IV-3", "row": "with two random drones",
                               "test_success_rate": 0.98, "test_mean_return": 153.69},
    "thesis/ch5-case2.1": {"table": "V", "row": "case 2.1", "test_success_rate": 1.0},
    "thesis/ch5-case2.2": {"table": "V", "row": "case 2.2", "test_success_rate": 0.94},
    "thesis/ch6-model1": {"table": "VI-4/VI-5", "row": "Model-1", "training_success": 0.95,
                          "test_success_rate": 1.0, "test_mean_return": 90.86,
                          "test_mean_steps": 8.98},
    "thesis/ch6-model2": {"table": "VI-4/VI-5", "row": "Model-2", "training_success": 0.98,
                          "test_success_rate": 1.0, "test_mean_return": 89.38,
                          "test_mean_steps": 11.92},
    "thesis/ch6-model3": {"table": "VI-4", "row": "Model-3", "training_success": 0.47},
    "thesis/ch6-model4": {"table": "VI-4", "row": "Model-4", "training_success": 0.88},
    "thesis/ch6-model5": {"table": "VI-4", "row": "Model-5", "training_success": 0.88},
    "thesis/ch6-model6": {"table": "VI-4", "row": "Model-6", "training_success": 0.83},
    "thesis/ch6-model7": {"table": "VI-4/VI-5", "row": "Model-7", "training_success": 0.05,
                          "test_success_rate": 0.03, "test_mean_return": -87.55,
                          "test_mean_steps": 56.97},
    "thesis/ch6-model8": {"table": "VI-4/VI-5", "row": "Model-8", "training_success": 0.86,
                          "test_success_rate": 0.92, "test_mean_return": 65.73,
                          "test_mean_steps": 32.01},
    "thesis/ch6-model9": {"table": "VI-4", "row": "Model-9", "training_success": 0.85},
    "thesis/ch7-2d-stationary": {"table": "VII-3", "row": "DRL-2D, stationary",
                                 "test_success_rate": 0.94},
    "thesis/ch7-2d-moving": {"table": "VII-3", "row": "DRL-2D, moving",
                             "test_success_rate": 0.96},
    "thesis/ch7-3d-stationary": {"table": "VII-3", "row": "DRL-3D, stationary",
                                 "test_success_rate": 0.93},
    "thesis/ch7-3d-moving": {"table": "VII-3", "row": "DRL-3D, moving",
                             "test_success_rate": 0.56},
    "thesis/ch7-3d-obstacle": {"table": "VII-4", "row": "DRL-3D, obstacle between",
                               "test_success_rate": 0.72},
}
"""The thesis' figures per preset (SPEC.md; Tables IV-3, V-2 results, VI-4, VI-5, VII-3,
VII-4); the ``-detector`` twins of Chapter VI share their model's row."""


THESIS_DIRECT: dict[str, dict[str, Any]] = {
    "thesis/ch7-3d-stationary": {"table": "VII-3", "row": "direct method, stationary",
                                 "test_success_rate": 1.0},
    "thesis/ch7-3d-moving": {"table": "VII-3", "row": "direct method, moving",
                             "test_success_rate": 1.0},
    "thesis/ch7-3d-obstacle": {"table": "VII-4", "row": "direct method, obstacle between",
                               "test_success_rate": 0.0},
}
"""The thesis' direct method (Algorithm VII.1) per preset: the row a ``baseline direct`` test
is set beside (other scripted pilots have none)."""


class ReportError(ValueError):
    """Inputs a report cannot be made from (the message names the path)."""


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


EVALUATION_KEYS = ("scenario", "episodes", "success_rate")
"""What makes a JSON file a test (``counterdrone evaluate --out``, ``baseline --out``), with
one of "checkpoint" (an agent) or "pilot" (a scripted pilot)."""


def read_evaluation(path: Path) -> dict[str, Any] | None:
    """The test in ``path``, or None where it is not one."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if (not isinstance(data, dict) or any(k not in data for k in EVALUATION_KEYS)
            or ("checkpoint" not in data and "pilot" not in data)):
        return None
    return data


def find_inputs(paths: Sequence[Path]) -> tuple[list[Path], list[Path]]:
    """(run folders, greedy-test files) among ``paths``: a run folder itself, every run folder
    inside a sweep folder (one level down), a test file, or the test files in a folder."""
    runs: list[Path] = []
    tests: list[Path] = []
    for p in paths:
        if (p / "metrics.csv").is_file():
            runs.append(p)
            continue
        if p.is_file():
            if read_evaluation(p) is None:
                raise ReportError(f"{p}: not a greedy test (`counterdrone evaluate --out` and "
                                  "`baseline --out` write one: checkpoint or pilot, "
                                  f"{', '.join(EVALUATION_KEYS)})")
            tests.append(p)
            continue
        inner = sorted(q for q in p.iterdir() if (q / "metrics.csv").is_file()) \
            if p.is_dir() else []
        found = sorted(q for q in p.glob("*.json") if read_evaluation(q) is not None) \
            if p.is_dir() else []
        if not inner and not found:
            raise ReportError(f"{p}: not a run folder (no metrics.csv), a sweep folder nor "
                              "a greedy test")
        runs.extend(inner)
        tests.extend(found)
    return runs, tests


def test_rows(files: Sequence[Path]) -> list[dict[str, Any]]:
    """One row per greedy test: its figures as ``evaluate`` wrote them, the thesis' test of
    that preset beside them."""
    rows = []
    for f in files:
        e = read_evaluation(f)
        assert e is not None
        scenario = str(e["scenario"])
        if "pilot" in e and "checkpoint" not in e:
            th = THESIS_DIRECT.get(scenario) if e["pilot"] == "direct" else None
        else:
            th = THESIS.get(scenario.removesuffix("-detector"))
        rows.append({
            "file": str(f), "scenario": scenario,
            "checkpoint": str(e["checkpoint"] if "checkpoint" in e else f"baseline {e['pilot']}"),
            "sensors": e.get("sensors"), "episodes": int(e["episodes"]),
            "success_rate": float(e["success_rate"]),
            "mean_return": None if e.get("mean_return") is None else float(e["mean_return"]),
            "mean_steps": None if e.get("mean_steps") is None else float(e["mean_steps"]),
            "time_to_catch_s": e.get("time_to_catch_s"),
            "crash_categories": e.get("crash_categories") or {},
            "outcomes": e.get("outcomes") or {},
            "thesis": th,
        })
    return rows


class Run:
    """One run folder's logs, read once."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.config: dict[str, Any] = json.loads((path / "config.json").read_text())
        except (OSError, ValueError) as exc:
            raise ReportError(f"{path}: config.json unreadable: {exc}") from None
        self.metrics = _rows(path / "metrics.csv")
        self.rewards = _rows(path / "rewards.csv")
        ev = path / "evaluations.csv"
        self.evaluations = _rows(ev) if ev.is_file() else []
        marker = path / "sweep-run.json"
        self.sweep: dict[str, Any] | None = (json.loads(marker.read_text())
                                             if marker.is_file() else None)

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def scenario(self) -> str:
        return str(self.config.get("scenario") or "")

    @property
    def variant(self) -> str:
        return str((self.sweep or {}).get("settings", {}).get("variant", ""))

    @property
    def anneal_step(self) -> int:
        eps = self.config.get("epsilon", {})
        return int(eps.get("warmup_steps", 0)) + int(eps.get("anneal_steps", 0))

    def training_success(self) -> float | None:
        if not self.metrics:
            return None
        ok = [m["outcome"] in self.config.get("success_outcomes", SUCCESS)
              for m in self.metrics]
        return sum(ok) / len(ok)

    def last_evaluation(self) -> dict[str, float] | None:
        if not self.evaluations:
            return None
        e = self.evaluations[-1]
        return {"step": int(e["step"]), "success_rate": float(e["success_rate"]),
                "mean_return": float(e["mean_return"]), "mean_steps": float(e["mean_steps"])}

    def test(self) -> dict[str, Any] | None:
        """The sweep's test of the best checkpoint on the run's own scenario, if it ran."""
        if not self.sweep or self.sweep.get("status") != "finished":
            return None
        row = self.sweep.get("row", {})
        return row.get("evaluation")


# -- figures ---------------------------------------------------------------------------------
def _figure(title: str, xlabel: str, ylabel: str) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return fig, ax


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def moving_mean(values: np.ndarray, window: int = MEAN_WINDOW) -> np.ndarray:
    """Mean of the last ``window`` values at each index (fewer at the start)."""
    c = np.cumsum(np.insert(values.astype(float), 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def run_figures(run: Run, out: Path) -> list[Path]:
    """The six figures of one run, written to ``out`` (created)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    tag = f"{run.name} ({run.scenario})"
    steps = np.array([int(r["step"]) for r in run.rewards])
    reward = np.array([float(r["reward"]) for r in run.rewards])

    fig, ax = _figure(f"Reward per step, {tag} (cf. thesis Figures IV-5, V-15, VI-6)",
                      "training step", "reward")
    ax.plot(steps, reward, ".", ms=1.5, color="tab:blue", alpha=0.4, label="reward")
    if len(reward):
        ax.plot(steps, moving_mean(reward), color="black", lw=1.2,
                label=f"{MEAN_WINDOW}-step mean")
    ax.axvline(run.anneal_step, color="tab:red", ls="--", lw=1,
               label=f"annealing point ({run.anneal_step})")
    ax.legend(loc="lower right", fontsize=8)
    paths.append(_save(fig, out / "reward_per_step.png"))

    fig, ax = _figure(f"Return per training episode by outcome, {tag} (cf. Figures VI-8, VI-9)",
                      "episode", "return")
    by: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for m in run.metrics:
        by[m["outcome"]].append((int(m["episode"]), float(m["return"])))
    for outcome, pts in sorted(by.items()):
        e, r = zip(*pts, strict=True)
        ax.scatter(e, r, s=8, color=OUTCOME_COLOURS.get(outcome, "tab:purple"),
                   label=f"{outcome} ({len(pts)})")
    if by:
        ax.legend(fontsize=8)
    paths.append(_save(fig, out / "returns_by_outcome.png"))

    fig, ax = _figure(f"Learner positions over training, {tag} (cf. Figures V-21, VI-10)",
                      "east, m", "north, m")
    pos = [(float(r["east_m"]), float(r["north_m"])) for r in run.rewards
           if r.get("north_m")]
    if pos:
        e_m, n_m = zip(*pos, strict=True)
        ax.plot(e_m, n_m, ".", ms=1, color="tab:blue", alpha=0.3, label="position each step")
    crashes = crash_positions(run)
    if crashes:
        e_c, n_c = zip(*[(c[1], c[0]) for c in crashes], strict=True)
        ax.scatter(e_c, n_c, marker="x", s=25, color="tab:red",
                   label=f"crash positions ({len(crashes)})")
    ax.set_aspect("equal", adjustable="datalim")
    if pos or crashes:
        ax.legend(fontsize=8)
    paths.append(_save(fig, out / "positions.png"))

    fig, ax = _figure(f"Crashed training episodes by category, {tag} (cf. Figure V-20)",
                      "category", "episodes")
    cats = crash_categories(run)
    ax.bar(list(cats) or ["(none)"], list(cats.values()) or [0], color="tab:red")
    paths.append(_save(fig, out / "crashes_by_category.png"))

    fig, ax = _figure(f"Action frequencies, {tag} (cf. Figure VI-11)", "action", "share")
    before, after = action_shares(run)
    n = max(len(before), len(after), 1)
    x = np.arange(n)
    ax.bar(x - 0.2, [before.get(i, 0.0) for i in range(n)], 0.4, label="before annealing point")
    ax.bar(x + 0.2, [after.get(i, 0.0) for i in range(n)], 0.4, label="after")
    ax.set_xticks(x)
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "action_frequencies.png"))

    fig, ax = _figure(f"Greedy evaluations, {tag}", "training step", "success rate")
    if run.evaluations:
        es = [int(e["step"]) for e in run.evaluations]
        ax.plot(es, [float(e["success_rate"]) for e in run.evaluations], "o-",
                color="tab:green", label="success rate")
        ax2 = ax.twinx()
        ax2.plot(es, [float(e["mean_return"]) for e in run.evaluations], "s--",
                 color="tab:blue", label="mean return")
        ax2.set_ylabel("mean return")
    ax.set_ylim(-0.05, 1.05)
    paths.append(_save(fig, out / "evaluations.png"))
    return paths


def run_label(run: Run) -> str:
    """A run's name and what tells it from its siblings: its learner precision where set."""
    precision = (run.config.get("dqn") or {}).get("precision")
    return f"{run.name} ({precision})" if precision else run.name


def episode_return_curve(run: Run, window: int = MEAN_WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """(training step at each episode's end, the mean return of the last ``window``
    episodes)."""
    steps = np.array([int(m["step"]) for m in run.metrics], dtype=np.int64)
    returns = np.array([float(m["return"]) for m in run.metrics])
    return steps, moving_mean(returns, window)


def comparison_figures(runs: list[Run], out: Path) -> list[Path]:
    """For each scenario with two or more runs (seeds, learner paths, sweep variants), one
    figure with the runs side by side: greedy success rate and the training episodes'
    100-episode mean return, against the training step."""
    groups: dict[str, list[Run]] = defaultdict(list)
    for r in runs:
        groups[r.scenario].append(r)
    paths = []
    for scenario, group in sorted(groups.items()):
        if len(group) < 2:
            continue
        import matplotlib.pyplot as plt

        fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
        top.set_title(f"{scenario}: {len(group)} runs side by side")
        for r in group:
            label = run_label(r)
            if r.evaluations:
                top.plot([int(e["step"]) for e in r.evaluations],
                         [float(e["success_rate"]) for e in r.evaluations], "o-", label=label)
            steps, mean = episode_return_curve(r)
            bottom.plot(steps, mean, lw=1.2, label=label)
        top.set_ylabel("greedy success rate")
        top.set_ylim(-0.05, 1.05)
        top.grid(alpha=0.3)
        top.legend(fontsize=8)
        bottom.set_xlabel("training step")
        bottom.set_ylabel(f"return, {MEAN_WINDOW}-episode mean")
        bottom.grid(alpha=0.3)
        tag = Path(scenario).stem if scenario.endswith(".toml") else scenario.replace("/", "-")
        name = f"compare-{tag}.png"
        paths.append(_save(fig, out / name))
    return paths


def crash_positions(run: Run) -> list[tuple[float, float, float]]:
    """(north, east, down) of the last step of every crashed or geofenced training episode."""
    last: dict[str, tuple[float, float, float]] = {}
    for r in run.rewards:
        if r.get("north_m"):
            last[r["episode"]] = (float(r["north_m"]), float(r["east_m"]), float(r["down_m"]))
    return [last[m["episode"]] for m in run.metrics
            if m["outcome"] in ("crash", "geofence") and m["episode"] in last]


def crash_categories(run: Run) -> dict[str, int]:
    return dict(Counter(m["crash_category"] or m["outcome"] for m in run.metrics
                        if m["outcome"] in ("crash", "geofence")))


def action_shares(run: Run) -> tuple[dict[int, float], dict[int, float]]:
    """Share of each action among the steps before and after the annealing point."""
    split = run.anneal_step
    acts = [(int(r["step"]), int(r["action"])) for r in run.rewards if r.get("action")]
    before = Counter(a for s, a in acts if s <= split)
    after = Counter(a for s, a in acts if s > split)
    nb, na = sum(before.values()) or 1, sum(after.values()) or 1
    return ({a: c / nb for a, c in before.items()}, {a: c / na for a, c in after.items()})


# -- tables ----------------------------------------------------------------------------------
def _stats(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {"mean": statistics.fmean(values), "spread": statistics.pstdev(values),
            "n": len(values)}


def tables(runs: list[Run]) -> dict[str, Any]:
    """Per (scenario, variant): the figures over its seeds, with the thesis' row."""
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        groups[(r.scenario, r.variant)].append(r)
    rows = []
    for (scenario, variant), group in sorted(groups.items()):
        evals = [e for e in (r.last_evaluation() for r in group) if e]
        tests = [t for t in (r.test() for r in group) if t]
        train = [t for t in (r.training_success() for r in group) if t is not None]
        row = {
            "scenario": scenario, "variant": variant, "runs": [r.name for r in group],
            "training_success": _stats(train),
            "eval_success_rate": _stats([e["success_rate"] for e in evals]),
            "eval_mean_return": _stats([e["mean_return"] for e in evals]),
            "eval_mean_steps": _stats([e["mean_steps"] for e in evals]),
            "eval_step": _stats([float(e["step"]) for e in evals]),
            "test_success_rate": _stats([float(t["success_rate"]) for t in tests]),
            "test_mean_return": _stats([float(t["mean_return"]) for t in tests]),
            "test_mean_steps": _stats([float(t["mean_steps"]) for t in tests]),
            "thesis": THESIS.get(scenario.removesuffix("-detector")),
        }
        rows.append(row)
    transfer = []
    by_task = {(_preset_name(r.scenario), r.config.get("seed"), r.variant): r for r in runs}
    for r in runs:
        src = (r.config.get("transfer") or {}).get("from_run")
        if not src:
            continue
        # The thesis' metrics set a transfer run against the same task learned from scratch
        # (Case 2.2 against 2.1), not against the run it started from (another task).
        counterpart = _scratch_counterpart(r.scenario)
        scratch = (by_task.get((counterpart, r.config.get("seed"), r.variant))
                   if counterpart else None)
        entry: dict[str, Any] = {"run": r.name, "from": str(src), "scratch_scenario": counterpart,
                                 "scratch": scratch.name if scratch else None, "metrics": None}
        if scratch is not None:
            from agents.tl_metrics import compare

            entry["metrics"] = compare(scratch.path, r.path)
        transfer.append(entry)
    return {"rows": rows, "transfer": transfer}


def _preset_name(scenario: str) -> str:
    """A scenario's preset name (a .toml path's ``name``), or the text where it resolves to
    none any more."""
    from scenarios.presets import resolve

    try:
        return resolve(scenario).name
    except (FileNotFoundError, KeyError, ValueError):
        return scenario


def _scratch_counterpart(scenario: str) -> str | None:
    """The preset of the same task trained from scratch (its ``[train]``
    ``scratch_counterpart``), for the transfer metrics."""
    from scenarios.presets import resolve

    try:
        return resolve(scenario).extra.get("train", {}).get("scratch_counterpart")
    except (FileNotFoundError, KeyError, ValueError):
        return None


def _cell(stat: dict[str, float] | None, pct: bool = False) -> str:
    if stat is None:
        return "-"
    m, s = stat["mean"], stat["spread"]
    if pct:
        return f"{100 * m:.0f} %" + (f" ± {100 * s:.0f}" if stat["n"] > 1 else "")
    return f"{m:.2f}" + (f" ± {s:.2f}" if stat["n"] > 1 else "")


def _thesis_cell(th: dict[str, Any] | None, key: str, pct: bool = False) -> str:
    if not th or key not in th:
        return "-"
    v = th[key]
    return f"{100 * v:.0f} %" if pct else f"{v:.2f}"


def _number(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _count(v: int | None) -> str:
    return "-" if v is None else f"{v:,}"


def markdown(tab: dict[str, Any]) -> str:
    lines = []
    if tab["rows"]:
        lines += ["| scenario | variant | runs | thesis table | training success (thesis) | "
                  "last greedy evaluation: success / return / steps | test: success (thesis) | "
                  "test return (thesis) | test steps (thesis) |",
                  "|---|---|---|---|---|---|---|---|---|"]
    for r in tab["rows"]:
        th = r["thesis"]
        lines.append(
            f"| {r['scenario']} | {r['variant'] or '-'} | {len(r['runs'])} | "
            f"{th['table'] if th else '-'} | {_cell(r['training_success'], True)} "
            f"({_thesis_cell(th, 'training_success', True)}) | "
            f"{_cell(r['eval_success_rate'], True)} / {_cell(r['eval_mean_return'])} / "
            f"{_cell(r['eval_mean_steps'])} | {_cell(r['test_success_rate'], True)} "
            f"({_thesis_cell(th, 'test_success_rate', True)}) | "
            f"{_cell(r['test_mean_return'])} ({_thesis_cell(th, 'test_mean_return')}) | "
            f"{_cell(r['test_mean_steps'])} ({_thesis_cell(th, 'test_mean_steps')}) |")
    if tab.get("tests"):
        lines += ([""] if lines else []) + [
            "Tests (`counterdrone evaluate --out`, `counterdrone baseline --out`):", "",
            "| checkpoint | scenario | sensors | episodes | thesis table | success (thesis) | "
            "return (thesis) | steps | time to catch best / median / worst, s | crashes |",
            "|---|---|---|---|---|---|---|---|---|---|"]
        for t in tab["tests"]:
            th = t["thesis"]
            ttc = t["time_to_catch_s"] or {}
            times = " / ".join("-" if ttc.get(k) is None else f"{ttc[k]:g}"
                               for k in ("best", "median", "worst"))
            crashes = ", ".join(f"{n} {c}" for c, n in sorted(
                t["crash_categories"].items(), key=lambda kv: -kv[1])) or "-"
            lines.append(
                f"| {t['checkpoint']} | {t['scenario']} | {t['sensors'] or '-'} | "
                f"{t['episodes']} | {th['table'] if th else '-'} | "
                f"{100 * t['success_rate']:.0f} % "
                f"({_thesis_cell(th, 'test_success_rate', True)}) | "
                f"{_number(t['mean_return'])} ({_thesis_cell(th, 'test_mean_return')}) | "
                f"{_number(t['mean_steps'])} | {times} | {crashes} |")
    if tab["transfer"]:
        lines += ["", "| run | transferred from | against (from scratch) | jump-start: curve / "
                      "first greedy evaluation | curve reaches the threshold (steps): scratch "
                      "/ transfer | crashed training episodes: scratch / transfer | last curve "
                      "point: scratch / transfer |", "|---|---|---|---|---|---|---|"]
        for t in tab["transfer"]:
            m = t["metrics"]
            if m is None:
                why = (f"no run of {t['scratch_scenario']} with its seed among the inputs"
                       if t["scratch_scenario"] else "its preset names no scratch counterpart")
                lines.append(f"| {t['run']} | {Path(t['from']).name} | {why} | - | - | - | - |")
                continue
            a, b = m["scratch"], m["transfer"]
            lines.append(
                f"| {t['run']} | {Path(t['from']).name} | {t['scratch']} | "
                f"{_number(m['jump_start_curve'])}"
                f" / {_number(m['jump_start_first_eval'])} | "
                f"{_count(a['time_to_threshold_steps'])} / {_count(b['time_to_threshold_steps'])}"
                f" | {a['crashed_episodes']} / {b['crashed_episodes']} | "
                f"{_number(a['last_curve_point'])} / {_number(b['last_curve_point'])} |")
    return "\n".join(lines) + "\n"


def write_report(paths: Sequence[Path], out: Path) -> dict[str, Any]:
    """Figures of every run and the tables of all, under ``out``; returns the index
    ``{"figures": [PATH...], "tables": {...}}`` (also ``out/report.json``)."""
    from agents.checkpoint import atomic_write_json, atomic_write_text

    run_paths, test_files = find_inputs(paths)
    runs = [Run(p) for p in run_paths]
    out.mkdir(parents=True, exist_ok=True)
    figures: list[str] = []
    for r in runs:
        figures += [str(p) for p in run_figures(r, out / r.name)]
    figures += [str(p) for p in comparison_figures(runs, out)]
    tab = tables(runs)
    tab["tests"] = test_rows(test_files)
    atomic_write_text(out / "tables.md", markdown(tab))
    index = jsonable({"figures": figures, "tables": tab})
    atomic_write_json(out / "report.json", index)
    return index
