"""Sweeps on Ray (`counterdrone sweep`) and the report (`counterdrone report`).

The runs fly a short copy of thesis/ch5-baseline (15-step episodes) for a few dozen steps: a
real environment, a real learner, a real local Ray with 2 CPUs (and one started with
`ray start --head`), so the sweep machinery (resume, skip, retry, summary) is what is tested,
not learning.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from scenarios.report import (
    ReportError,
    Run,
    crash_positions,
    episode_return_curve,
    moving_mean,
    write_report,
)
from scenarios.sweep import (
    SweepError,
    build_sweep,
    execute_run,
    load_sweep,
    run_config,
    run_sweep,
)

PRESET = Path(__file__).resolve().parents[1] / "scenarios/presets/thesis/ch5-baseline.toml"
SETTINGS = {"total_steps": 60, "eval_interval": 30, "eval_episodes": 1,
            "epsilon.warmup_steps": 20, "epsilon.anneal_steps": 30, "replay.beta_steps": 60,
            "checkpoint_interval": 15}


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory: pytest.TempPathFactory) -> str:
    d = tmp_path_factory.mktemp("scenario")
    text = PRESET.read_text().replace('name = "thesis/ch5-baseline"', 'name = "short-ch5"')
    text = text.replace("max_steps = 300", "max_steps = 15")
    path = d / "short-ch5.toml"
    path.write_text(text)
    return str(path)


def _sweep_table(scenario: str, out: Path, seeds: list[int] | None = None) -> dict:
    return {"name": "t", "out": str(out), "scenarios": [scenario], "seeds": seeds or [0, 1],
            "set": dict(SETTINGS), "cpus_per_run": 1, "evaluation": {"episodes": 2}}


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize(("patch", "needle"), [
    ({"bogus": 1}, "key 'bogus' unknown"),
    ({"scenarios": ["thesis/no-such-preset"]}, "key 'scenarios': 'thesis/no-such-preset'"),
    ({"scenarios": []}, "key 'scenarios': a non-empty list"),
    ({"seeds": []}, "key 'seeds'"),
    ({"set": {"dqn.no_such_option": 1}}, "key 'dqn.no_such_option': not a `counterdrone train`"),
    ({"set": {"total_steps": "many"}}, "key 'total_steps': expected an integer"),
    ({"set": {"seed": 3}}, "key 'seed': set it with the sweep's seeds"),
    ({"variant": [{"name": "a", "set": {"dqn.lr": "x"}}]}, "key 'dqn.lr': expected a number"),
    ({"evaluation": {"episodes": 2, "scenario": "x"}}, "key 'evaluation.scenario' unknown"),
    ({"cpus_per_run": 0}, "key 'cpus_per_run'"),
    ({"steps": 0}, "key 'steps': an integer >= 1"),
    ({"steps": "5k"}, "key 'steps': an integer >= 1"),
])
def test_bad_sweeps_are_errors_naming_the_key(short_scenario: str, tmp_path: Path,
                                              patch: dict, needle: str) -> None:
    table = {**_sweep_table(short_scenario, tmp_path / "sw"), **patch}
    with pytest.raises(SweepError, match=needle.replace("(", r"\(").replace("[", r"\[")):
        build_sweep(table, "bad.toml")
    assert not (tmp_path / "sw").exists()  # nothing started


def test_sweep_steps_shortens_each_run_in_its_thesis_ratio(tmp_path: Path) -> None:
    """``steps = N``: every run N steps long, beta over the run, each preset's annealing scaled
    by N / its thesis steps (Model-3 15,000 of 24,795; Model-7 100,000 of 42,060 stays longer
    than the run); ``[set]`` still wins."""
    table = {"name": "t", "out": str(tmp_path / "sw"), "steps": 5000,
             "scenarios": ["thesis/ch6-model3", "thesis/ch6-model7"], "seeds": [0]}
    m3, m7 = build_sweep(table, "s.toml").runs
    assert m3.overrides["total_steps"] == m7.overrides["total_steps"] == 5000
    assert m3.overrides["replay.beta_steps"] == 5000
    assert m3.overrides["epsilon.anneal_steps"] == round(15000 * 5000 / 24795) == 3025
    assert m7.overrides["epsilon.anneal_steps"] == round(100000 * 5000 / 42060) == 11888
    run = run_config(m3)
    assert (run.total_steps, run.epsilon.anneal_steps, run.replay.beta_steps) == (5000, 3025, 5000)
    table["set"] = {"epsilon.anneal_steps": 100}
    assert build_sweep(table, "s.toml").runs[0].overrides["epsilon.anneal_steps"] == 100


def test_shipped_sweep_files_parse() -> None:
    files = sorted((Path(__file__).resolve().parents[1] / "scenarios/sweeps").glob("*.toml"))
    assert {f.stem for f in files} >= {"ch4-nav", "ch4-nav-quick", "ch5", "ch5-quick",
                                       "ch6-models", "ch6-models-5k", "ch6-models-quick", "ch7",
                                       "ch7-quick"}
    for f in files:
        sweep = load_sweep(f)
        assert sweep.runs and all(r.eval_episodes > 0 for r in sweep.runs)


def test_local_ray_sweep_runs_resumes_skips_and_reports(short_scenario: str,
                                                        tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    sweep = build_sweep(_sweep_table(short_scenario, out), "t.toml")
    # Run s1 half-way in-process and stop it, as a killed sweep leaves it.
    s1 = next(r for r in sweep.runs if r.seed == 1)
    from agents.train import train
    from scenarios.sweep import run_config
    from scenarios.training import make_env

    class Killed(Exception):
        pass

    def kill_at_30(step: int, episode: int) -> None:
        if step >= 30:
            raise Killed

    Path(s1.out_dir).mkdir(parents=True)
    with pytest.raises(Killed):
        train(lambda: make_env(s1.scenario), run_config(s1), s1.out_dir, callback=kill_at_30)
    said: list[str] = []
    summary = run_sweep(sweep, num_cpus=2, say=said.append, poll_s=1.0)
    assert summary["engine"] == "ray" and summary["ray_version"]
    status = {r["name"]: r["status"] for r in summary["runs"]}
    assert status == {"short-ch5-s0": "finished", "short-ch5-s1": "resumed"}
    for r in summary["runs"]:
        assert r["steps"] == 60
        assert r["evaluation"]["episodes"] == 2 and 0.0 <= r["evaluation"]["success_rate"] <= 1
        assert sum(int(m["steps"]) for m in _rows(Path(r["dir"]) / "metrics.csv")) == 60
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    # The resumed run ends where the uninterrupted one would: same seed, same logs.
    whole = tmp_path / "whole-s1"
    execute_run(s1.__class__(**{**s1.__dict__, "out_dir": str(whole)}))
    assert _rows(whole / "rewards.csv") == _rows(Path(s1.out_dir) / "rewards.csv")
    # Again: no work.
    again = run_sweep(sweep, num_cpus=2, say=said.append, poll_s=1.0)
    assert {r["status"] for r in again["runs"]} == {"skipped"}
    assert [r["evaluation"] for r in again["runs"]] == [r["evaluation"] for r in summary["runs"]]

    # The report of the sweep: every figure of every run, tables equal to the CSVs.
    index = write_report([out], tmp_path / "report")
    names = {Path(p).name for p in index["figures"]}
    compare = "compare-short-ch5.png"
    assert names == {"reward_per_step.png", "returns_by_outcome.png", "positions.png",
                     "crashes_by_category.png", "action_frequencies.png", "evaluations.png",
                     compare}
    assert len(index["figures"]) == 13  # six per run, the two seeds side by side
    import matplotlib.image as mpimg

    for p in index["figures"]:
        img = mpimg.imread(p)
        size = (700, 800) if Path(p).name == compare else (450, 800)
        assert img.shape[:2] == size and img[..., :3].std() > 0.01  # drawn, not blank
    (row,) = index["tables"]["rows"]
    runs = [Path(r["dir"]) for r in summary["runs"]]
    trained = [np.mean([m["outcome"] == "caught" for m in _rows(d / "metrics.csv")])
               for d in runs]
    assert row["training_success"]["mean"] == pytest.approx(np.mean(trained))
    last = [float(_rows(d / "evaluations.csv")[-1]["mean_return"]) for d in runs]
    assert row["eval_mean_return"]["mean"] == pytest.approx(np.mean(last))
    assert row["eval_mean_return"]["spread"] == pytest.approx(np.std(last))
    tests = [r["evaluation"]["mean_steps"] for r in summary["runs"]]
    assert row["test_mean_steps"]["mean"] == pytest.approx(np.mean(tests))
    assert (tmp_path / "report" / "tables.md").read_text().count("short-ch5") == 1
    # A plotted value read back: the reward figure's 100-step mean and the crash markers.
    run = Run(runs[0])
    rewards = np.array([float(r["reward"]) for r in run.rewards])
    assert moving_mean(rewards)[-1] == pytest.approx(rewards[-100:].mean())
    assert moving_mean(rewards)[9] == pytest.approx(rewards[:10].mean())
    steps, mean_return = episode_return_curve(run)  # the comparison figure's lower curve
    returns = [float(m["return"]) for m in run.metrics]
    assert list(steps) == [int(m["step"]) for m in run.metrics]
    assert mean_return[-1] == pytest.approx(np.mean(returns[-100:]))
    crashed = [m["episode"] for m in run.metrics if m["outcome"] in ("crash", "geofence")]
    lasts = {r["episode"]: r for r in run.rewards}
    assert crash_positions(run) == [(float(lasts[e]["north_m"]), float(lasts[e]["east_m"]),
                                     float(lasts[e]["down_m"])) for e in crashed]


def test_a_run_of_other_settings_in_the_folder_is_refused(short_scenario: str,
                                                         tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    sweep = build_sweep(_sweep_table(short_scenario, out, [0]), "t.toml")
    (out / "short-ch5-s0").mkdir(parents=True)
    (out / "short-ch5-s0" / "sweep-run.json").write_text(json.dumps(
        {"status": "finished", "settings": {"scenario": "other"}}))
    with pytest.raises(SweepError, match="holds a run with other settings"):
        run_sweep(sweep, num_cpus=2, say=lambda s: None)


@pytest.fixture(scope="module")
def transfer_scenario(short_scenario: str) -> str:
    """A preset that starts from short-ch5's weights, its head frozen (as Chapter V's 2.2
    starts from the Baseline)."""
    path = Path(short_scenario).with_name("short-ch5-tl.toml")
    text = Path(short_scenario).read_text().replace('name = "short-ch5"',
                                                    'name = "short-ch5-tl"')
    text = text.replace("[train]\n", '[train]\ntransfer_from = "short-ch5"\nfreeze = ["head"]\n'
                        'scratch_counterpart = "short-ch5"\n')  # the same task, here
    assert 'transfer_from = "short-ch5"' in text
    path.write_text(text)
    return str(path)


def test_a_preset_that_transfers_starts_from_its_sources_run(transfer_scenario: str,
                                                             short_scenario: str,
                                                             tmp_path: Path) -> None:
    table = {**_sweep_table(transfer_scenario, tmp_path / "sw"),
             "scenarios": [transfer_scenario, short_scenario]}
    runs = {r.name: r for r in build_sweep(table, "t.toml").runs}
    for seed in (0, 1):
        tl, src = runs[f"short-ch5-tl-s{seed}"], runs[f"short-ch5-s{seed}"]
        assert tl.source == src.name and src.source is None  # the same seed's run
        assert tl.overrides["transfer.from_run"] == src.out_dir
        assert run_config(tl).transfer.freeze == ("head",)  # the preset's [train] freeze
    from scenarios.sweep import _in_dependency_order

    order = [r.name for r in _in_dependency_order(list(runs.values()))]
    assert order.index("short-ch5-s0") < order.index("short-ch5-tl-s0")
    assert order.index("short-ch5-s1") < order.index("short-ch5-tl-s1")
    # Without its source in the sweep: refused, naming both, unless told otherwise.
    alone = {**table, "scenarios": [transfer_scenario]}
    with pytest.raises(SweepError, match="'short-ch5' .*transfer = false"):
        build_sweep(alone, "t.toml")
    assert all(r.source is None and "transfer.from_run" not in r.overrides
               for r in build_sweep({**alone, "transfer": False}, "t.toml").runs)
    given = {**alone, "set": {**SETTINGS, "transfer.from_run": "runs/elsewhere"}}
    (run,) = {r.source for r in build_sweep(given, "t.toml").runs}
    assert run is None
    with pytest.raises(SweepError, match="key 'transfer': true or false"):
        build_sweep({**table, "transfer": "yes"}, "t.toml")
    # The thesis' presets: Chapter V's transfer cases chain to the Baseline; Model-2 takes
    # Model-3's experiences (replay memory), not weights.
    ch5 = build_sweep(load_sweep_text("scenarios/sweeps/ch5.toml"), "ch5.toml")
    assert {r.name: r.source for r in ch5.runs if r.source} == {
        f"ch5-case{c}-s{s}": f"ch5-baseline-s{s}" for c in ("1.2", "1.4", "2.2")
        for s in (0, 1, 2)}
    m2 = next(r for r in build_sweep(load_sweep_text("scenarios/sweeps/ch6-models.toml"),
                                     "ch6.toml").runs if r.name == "ch6-model2-s0")
    assert m2.source == "ch6-model3-s0"
    assert (run_config(m2).transfer.weights, run_config(m2).transfer.replay) == (False, True)


def test_plan_lists_the_runs_in_order_with_their_steps_and_what_is_on_disk(
        transfer_scenario: str, short_scenario: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """``sweep --plan``: every run in the order it can start, its steps and its state on disk,
    nothing started; after the source run trains, it shows finished and the steps to train
    drop by its length."""
    from scenarios.cli import main
    from scenarios.sweep import plan_sweep

    table = {**_sweep_table(transfer_scenario, tmp_path / "sw", [0]),
             "scenarios": [transfer_scenario, short_scenario]}
    sweep = build_sweep(table, "t.toml")
    plan = plan_sweep(sweep)
    assert [(r["name"], r["from"], r["status"], r["steps"], r["steps_done"])
            for r in plan["runs"]] == [("short-ch5-s0", None, "new", 60, 0),
                                       ("short-ch5-tl-s0", "short-ch5-s0", "new", 60, 0)]
    assert plan["steps"] == plan["steps_to_train"] == 120
    assert not (tmp_path / "sw").exists()  # nothing started, no folder made
    source = next(r for r in sweep.runs if r.source is None)
    execute_run(source)
    plan = plan_sweep(sweep)
    assert [r["status"] for r in plan["runs"]] == ["finished", "new"]
    assert (plan["steps"], plan["steps_to_train"]) == (120, 60)
    sweep_file = tmp_path / "t.toml"
    sweep_file.write_text(
        f'name = "t"\nout = "{tmp_path / "sw"}"\nscenarios = ["{transfer_scenario}", '
        f'"{short_scenario}"]\nseeds = [0]\ncpus_per_run = 1\n[set]\n'
        + "".join(f'"{k}" = {v}\n' for k, v in SETTINGS.items())
        + "[evaluation]\nepisodes = 2\n")
    assert main(["sweep", str(sweep_file), "--plan", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["runs"] == plan["runs"]
    assert main(["sweep", str(sweep_file), "--plan"]) == 0
    text = capsys.readouterr().out
    assert "2 runs, 120 steps, 60 to train" in text
    assert "short-ch5-tl-s0: 60 steps, new, from short-ch5-s0" in text


def load_sweep_text(rel: str) -> dict:
    import tomllib

    return tomllib.loads((Path(__file__).resolve().parents[1] / rel).read_text())


def test_ray_runs_a_transfer_after_its_source_and_reports_a_failed_source(
        transfer_scenario: str, short_scenario: str, tmp_path: Path) -> None:
    """On a local Ray (2 CPUs, so both runs could start at once): the transfer run starts when
    its source has finished, from the source's best weights (its frozen head equals the
    source's); a source that fails leaves its transfer failed, saying why."""
    import ray
    import torch

    table = {**_sweep_table(transfer_scenario, tmp_path / "sw", [0]),
             "scenarios": [transfer_scenario, short_scenario]}
    sweep = build_sweep(table, "t.toml")
    broken = build_sweep({**table, "out": str(tmp_path / "broken")}, "t.toml")
    src_dir = Path(next(r for r in broken.runs if r.source is None).out_dir)
    src_dir.parent.mkdir(parents=True)
    src_dir.write_text("a file where the run's folder goes")  # the source cannot start
    said: list[str] = []
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        summary = run_sweep(sweep, say=said.append, poll_s=1.0)
        failed = run_sweep(broken, say=lambda s: None, poll_s=1.0)
    finally:
        ray.shutdown()
    rows = {r["name"]: r for r in summary["runs"]}
    assert [r["status"] for r in summary["runs"]] == ["finished", "finished"]
    assert rows["short-ch5-tl-s0"]["from"] == "short-ch5-s0"
    assert any("short-ch5-tl-s0 waits for short-ch5-s0" in line for line in said)
    best = torch.load(Path(rows["short-ch5-s0"]["dir"]) / "checkpoints" / "best.pt",
                      weights_only=False)["agent"]["q"]
    tl = torch.load(Path(rows["short-ch5-tl-s0"]["dir"]) / "checkpoints" / "last.pt",
                    weights_only=False)["agent"]["q"]
    assert torch.equal(tl["head.weight"], best["head.weight"])  # loaded, then frozen
    assert not torch.equal(tl["dense1.weight"], best["dense1.weight"])  # then trained
    # The report's transfer metrics set the transfer run against its scratch counterpart.
    from agents.tl_metrics import compare

    index = write_report([tmp_path / "sw"], tmp_path / "report")
    (entry,) = index["tables"]["transfer"]
    assert (entry["run"], entry["scratch"]) == ("short-ch5-tl-s0", "short-ch5-s0")
    want = compare(Path(rows["short-ch5-s0"]["dir"]), Path(rows["short-ch5-tl-s0"]["dir"]))
    assert entry["metrics"] == json.loads(json.dumps(want))
    md = (tmp_path / "report" / "tables.md").read_text()
    crashed = (want["scratch"]["crashed_episodes"], want["transfer"]["crashed_episodes"])
    assert f"| {crashed[0]} / {crashed[1]} |" in md
    alone = write_report([Path(rows["short-ch5-tl-s0"]["dir"])], tmp_path / "report-tl")
    assert alone["tables"]["transfer"][0]["metrics"] is None
    assert "no run of short-ch5 with its seed among the inputs" in (
        tmp_path / "report-tl" / "tables.md").read_text()
    status = {r["name"]: (r["status"], r.get("error", "")) for r in failed["runs"]}
    assert status["short-ch5-s0"][0] == "failed"
    assert status["short-ch5-tl-s0"][0] == "failed"
    assert "its transfer source short-ch5-s0 did not finish" in status["short-ch5-tl-s0"][1]


def test_report_of_a_folder_without_runs_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ReportError, match="not a run folder"):
        write_report([tmp_path], tmp_path / "out")


def test_report_tabulates_greedy_tests_written_by_evaluate(tmp_path: Path) -> None:
    """`evaluate --out` writes the test a results table is drawn from; `report` puts each
    test beside the thesis' figure for its preset, with the numbers the file holds."""
    from scenarios.cli import main

    tests = tmp_path / "tests"
    for preset in ("thesis/ch7-3d-stationary", "thesis/ch7-3d-obstacle"):
        assert main(["evaluate", "pretrained:ch7-drl3d", "--scenario", preset, "--episodes",
                     "2", "--out", str(tests / f"{preset.split('/')[1]}.json")]) == 0
    assert main(["baseline", "direct", "--scenario", "thesis/ch7-3d-obstacle", "--episodes",
                 "2", "--out", str(tests / "direct-obstacle.json")]) == 0
    (tests / "notes.json").write_text('{"not": "a test"}')  # ignored inside a folder
    index = write_report([tests], tmp_path / "out")
    rows = index["tables"]["tests"]
    assert [r["scenario"] for r in rows] == ["thesis/ch7-3d-obstacle",  # file name order
                                            "thesis/ch7-3d-stationary",
                                            "thesis/ch7-3d-obstacle"]
    direct = rows.pop()
    assert direct["checkpoint"] == "baseline direct" and direct["mean_return"] is None
    assert direct["success_rate"] == 0.0 and direct["crash_categories"] == {"drone": 2}
    assert direct["thesis"]["test_success_rate"] == 0.0  # the direct method's own row
    for r in rows:
        written = json.loads(Path(r["file"]).read_text())
        assert r["episodes"] == 2 and r["success_rate"] == written["success_rate"]
        assert r["mean_return"] == written["mean_return"]
        assert r["checkpoint"] == "pretrained:ch7-drl3d"  # no install folder in the file
    assert rows[0]["thesis"]["test_success_rate"] == 0.72  # Table VII-4
    md = (tmp_path / "out" / "tables.md").read_text()
    assert "| baseline direct | thesis/ch7-3d-obstacle |" in md
    line = next(x for x in md.splitlines() if "ch7-drl3d | thesis/ch7-3d-obstacle" in x)
    assert f"{100 * rows[0]['success_rate']:.0f} % (72 %)" in line
    assert f"{rows[0]['mean_return']:.2f}" in line
    with pytest.raises(ReportError, match="not a greedy test"):
        write_report([tests / "notes.json"], tmp_path / "out2")


def _ray_bin() -> str:
    return str(Path(sys.executable).with_name("ray"))


def test_sweep_cli_on_a_ray_cluster_retries_a_killed_worker(short_scenario: str,
                                                            tmp_path: Path) -> None:
    """`ray start --head` on 127.0.0.1, the sweep submitted to its address; the worker of the
    run is killed once it has logged an episode: Ray starts the task again and it resumes."""
    port = 20000 + os.getpid() % 20000
    env = {**os.environ, "RAY_ADDRESS": ""}
    # --block keeps the cluster's processes in this process group: the test stops its own
    # cluster only (`ray stop` would stop every Ray of the machine, other users' included).
    ray_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's sockets live in it
    head = subprocess.Popen(
        [_ray_bin(), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
         f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
         "--disable-usage-stats", f"--temp-dir={ray_dir}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    try:
        up = time.monotonic() + 120
        while True:  # the head's GCS answers on its port once it is up
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert head.poll() is None, "ray start --head exited"
                assert time.monotonic() < up, "the Ray head did not come up in 120 s"
                time.sleep(0.5)
        out = tmp_path / "sweep"
        sweep_file = tmp_path / "t.toml"
        sets = "\n".join(f'"{k}" = {json.dumps(v)}' for k, v in
                         {**SETTINGS, "total_steps": 90}.items())
        sweep_file.write_text(
            f'name = "t"\nout = "{out}"\nscenarios = ["{short_scenario}"]\nseeds = [0]\n'
            f'max_retries = 2\n[set]\n{sets}\n[evaluation]\nepisodes = 1\n')
        proc = subprocess.Popen(
            [sys.executable, "-m", "scenarios.cli", "sweep", str(sweep_file), "--address",
             f"127.0.0.1:{port}", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, env=env, cwd=Path(__file__).resolve().parents[1])
        metrics = out / "short-ch5-s0" / "metrics.csv"
        hang = time.monotonic() + 1800  # a guard against a hung sweep, not a speed bound
        while not (metrics.is_file() and len(_rows(metrics)) >= 2
                   and (out / "short-ch5-s0" / "checkpoints" / "last.pt").is_file()):
            assert proc.poll() is None, "the sweep ended before its run was killed"
            assert time.monotonic() < hang, "no two episodes logged in 30 min: hung"
            time.sleep(0.05)
        # Only this cluster's worker: the processes of the head's session.
        killed = subprocess.run(["pkill", "-KILL", "-s", str(head.pid), "-f",
                                 "ray::execute_run"])
        assert killed.returncode == 0, "no Ray worker running the run was found"
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr[-3000:]
        summary = json.loads(stdout.strip().splitlines()[-1])
        (run,) = summary["runs"]
        assert run["status"] == "resumed" and run["steps"] == 90
        assert sum(int(m["steps"]) for m in _rows(metrics)) == 90
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
        shutil.rmtree(ray_dir, ignore_errors=True)
