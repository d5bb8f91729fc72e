"""Thesis Chapter VII's comparison (Tables VII-3 and VII-4): every method on the Chapter VII
presets, side by side with the thesis' rows (``counterdrone compare``).

Methods and where they fly (presets ``thesis/ch7-...``):

- ``drl-2d``: ``2d-stationary``, ``2d-moving``; a greedy checkpoint (``--drl-2d RUN``);
- ``drl-3d``: ``3d-stationary``, ``3d-moving``, ``3d-obstacle``; a greedy checkpoint (default
  the shipped Chapter VII DRL-3D policy, ``DEFAULT_DRL_3D``);
- ``direct``, ``pronav``: the 3D presets; the scripted pilots through MAVLink;
- ``human:NAME``: the pilot station's episodes of the 3D presets (``out/pilot/NAME/``).

Each cell: ``success_rate``, ``best_s``, ``worst_s``, ``median_s`` (time to catch over the
successful episodes), ``episodes``, ``times_s``. A human's cell follows the thesis' selection:
times over the pilot's best 10 catches (the scoreboard), success over every episode flown.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

THESIS: dict[str, dict[str, dict[str, dict[str, float | None]]]] = {
    "VII-3": {
        "drl-2d": {"stationary": {"success_rate": 0.94, "best_s": 8.9, "worst_s": 48.2},
                   "moving": {"success_rate": 0.96, "best_s": 9.2, "worst_s": 75.6}},
        "drl-3d": {"stationary": {"success_rate": 0.93, "best_s": 9.2, "worst_s": 30.7},
                   "moving": {"success_rate": 0.56, "best_s": 10.9, "worst_s": 81.0}},
        "human": {"stationary": {"success_rate": 1.0, "best_s": 4.5, "worst_s": 156.5},
                  "moving": {"success_rate": 1.0, "best_s": 5.0, "worst_s": 143.1}},
        "direct": {"stationary": {"success_rate": 1.0, "best_s": 4.3, "worst_s": 4.7},
                   "moving": {"success_rate": 1.0, "best_s": 3.1, "worst_s": 5.8}},
    },
    "VII-4": {
        "drl-3d": {"obstacle": {"success_rate": 0.72, "best_s": 11.9, "worst_s": 17.2}},
        "direct": {"obstacle": {"success_rate": 0.0, "best_s": None, "worst_s": None}},
    },
}
"""Tables VII-3 and VII-4 as printed (no medians; the human row pools both pilots' best 10)."""

PRESETS_3D = {"stationary": "thesis/ch7-3d-stationary", "moving": "thesis/ch7-3d-moving",
              "obstacle": "thesis/ch7-3d-obstacle"}
PRESETS_2D = {"stationary": "thesis/ch7-2d-stationary", "moving": "thesis/ch7-2d-moving"}
TABLE_OF = {"stationary": "VII-3", "moving": "VII-3", "obstacle": "VII-4"}
METHODS = ("drl-2d", "drl-3d", "direct", "pronav", "human")
DEFAULT_DRL_3D = "pretrained:ch7-drl3d"
"""The DRL-3D row's policy unless one is given: the shipped Chapter VII DRL-3D agent."""
HUMAN_BEST = 10


def cell(times: list[float], episodes: int) -> dict[str, Any]:
    return {"success_rate": len(times) / episodes if episodes else None,
            "best_s": min(times) if times else None,
            "worst_s": max(times) if times else None,
            "median_s": statistics.median(times) if times else None,
            "episodes": episodes, "times_s": [round(t, 3) for t in times]}


def scripted_cell(pilot_name: str, scenario: str, episodes: int, seed: int) -> dict[str, Any]:
    import gymnasium as gym

    import sim_bridge.envs
    from agents.pilots import PILOTS
    from scenarios.presets import resolve
    from sim_bridge.envs.pilot_runner import fly_episode

    sc = resolve(scenario)
    env: Any = gym.make(sim_bridge.envs.KIND_TO_ID[sc.extra["env"]["kind"]],
                        scenario=sc).unwrapped
    try:
        pilot = PILOTS[pilot_name]()
        runs = [fly_episode(env, pilot, seed + i) for i in range(episodes)]
    finally:
        env.close()
    return cell([r["time_s"] for r in runs if r["outcome"] == "caught"], episodes)


def drl_cell(source: str, scenario: str, episodes: int, seed: int) -> dict[str, Any]:
    from agents.train import _episode_time, load_agent
    from scenarios.training import make_env, resolve_source

    env = make_env(scenario)
    try:
        agent, _ = load_agent(resolve_source(source), env.observation_space, env.action_space)
        times = []
        for ep in range(episodes):
            obs, info = env.reset(seed=seed + ep)
            steps, done = 0, False
            while not done:
                obs, _, terminated, truncated, info = env.step(int(agent.act(obs, 0.0)))
                steps += 1
                done = terminated or truncated
            if info.get("outcome") == "caught":
                times.append(_episode_time(steps, info))
    finally:
        env.close()
    return cell(times, episodes)


def human_cells(pilots_dir: Path) -> dict[str, dict[str, dict[str, Any]]]:
    """``human:NAME`` -> condition -> cell, from the pilot station's folders."""
    from scenarios.pilot_station.episodes import scenario_slug

    out: dict[str, dict[str, dict[str, Any]]] = {}
    if not pilots_dir.is_dir():
        return out
    for pilot in sorted(p for p in pilots_dir.iterdir() if p.is_dir()):
        for cond, preset in PRESETS_3D.items():
            folder = pilot / scenario_slug(preset)
            summaries = []
            for f in sorted(folder.glob("episode-*.json")):
                try:
                    s = json.loads(f.read_text())
                except (OSError, json.JSONDecodeError):
                    continue
                if s.get("outcome") is not None:
                    summaries.append(s)
            if not summaries:
                continue
            caught = sorted(s["time_to_catch_s"] for s in summaries
                            if s["outcome"] == "caught" and s["time_to_catch_s"] is not None)
            c = cell(caught[:HUMAN_BEST], len(summaries))
            c["success_rate"] = len(caught) / len(summaries)
            c["selected"] = f"best {HUMAN_BEST} catches"
            out.setdefault(f"human:{pilot.name}", {})[cond] = c
    return out


def compare(episodes: int = 100, methods: tuple[str, ...] = METHODS,
            drl_3d: str = DEFAULT_DRL_3D, drl_2d: str | None = None,
            pilots_dir: Path = Path("out/pilot"), seed: int = 0,
            progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The two tables: our methods' cells and the thesis' rows."""
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; known: {', '.join(METHODS)}")
    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    tables: dict[str, dict[str, dict[str, Any]]] = {"VII-3": {}, "VII-4": {}}
    skipped: dict[str, str] = {}

    def put(method: str, cond: str, c: dict[str, Any]) -> None:
        tables[TABLE_OF[cond]].setdefault(method, {})[cond] = c
        if progress is not None:
            progress(f"{method:10s} {cond:10s} success {c['success_rate']:.0%}")

    for method in methods:
        if method in ("direct", "pronav"):
            for cond, preset in PRESETS_3D.items():
                put(method, cond, scripted_cell(method, preset, episodes, seed))
        elif method == "drl-3d":
            for cond, preset in PRESETS_3D.items():
                put(method, cond, drl_cell(drl_3d, preset, episodes, seed))
        elif method == "drl-2d":
            if drl_2d is None:
                skipped["drl-2d"] = "no checkpoint given (--drl-2d RUN: train one on "\
                                    "thesis/ch7-2d-stationary, see docs/results.md)"
                continue
            for cond, preset in PRESETS_2D.items():
                put(method, cond, drl_cell(drl_2d, preset, episodes, seed))
        else:
            humans = human_cells(pilots_dir)
            if not humans:
                skipped["human"] = f"no pilot station episodes under {pilots_dir}/"
            for name, cells in humans.items():
                for cond, c in cells.items():
                    put(name, cond, c)
    return {"episodes": episodes, "seed": seed, "tables": tables, "thesis": THESIS,
            "skipped": skipped}


def _fmt(c: dict[str, Any] | None) -> str:
    if c is None:
        return "-"
    sr = c.get("success_rate")
    parts = ["-" if sr is None else f"{sr:.0%}"]
    for k in ("best_s", "worst_s", "median_s"):
        if k in c:
            parts.append("-" if c[k] is None else f"{c[k]:.1f}")
    return " / ".join(parts)


def markdown(result: dict[str, Any]) -> str:
    lines = []
    for table, conds in (("VII-3", ("stationary", "moving")), ("VII-4", ("obstacle",))):
        lines.append(f"### Table {table} (success / best / worst / median s; thesis: success "
                     "/ best / worst)\n")
        lines.append("| method | " + " | ".join(f"{c} (ours) | {c} (thesis)" for c in conds)
                     + " |")
        lines.append("|---" * (1 + 2 * len(conds)) + "|")
        ours = result["tables"][table]
        thesis = result["thesis"][table]
        names = list(ours) + [m for m in thesis if m not in ours and not
                              (m == "human" and any(k.startswith("human:") for k in ours))]
        for m in names:
            t = thesis.get("human" if m.startswith("human:") else m, {})
            row = [m]
            for c in conds:
                row += [_fmt(ours.get(m, {}).get(c)), _fmt(t.get(c))]
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    for m, why in result.get("skipped", {}).items():
        lines.append(f"- {m}: not run: {why}")
    return "\n".join(lines) + "\n"


def box_plot(result: dict[str, Any], path: Path) -> None:
    """Time to catch per method, one panel per condition (thesis Figure VII-9's layout)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = [("VII-3", "stationary"), ("VII-3", "moving"), ("VII-4", "obstacle")]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5))
    for ax, (table, cond) in zip(axes, conds, strict=True):
        data, labels = [], []
        for m, cells in result["tables"][table].items():
            c = cells.get(cond)
            if c is not None and c["times_s"]:
                data.append(c["times_s"])
                labels.append(m)
        if data:
            ax.boxplot(data, tick_labels=labels)
        else:
            ax.text(0.5, 0.5, "no catches", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(f"Table {table}: {cond}")
        ax.set_ylabel("time to catch (s)")
        ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
