"""``counterdrone compare``: Tables VII-3 / VII-4 beside the thesis' rows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from scenarios.cli import main
from scenarios.compare import THESIS, human_cells, markdown


def _human_episodes(root: Path) -> None:
    """Episode summaries as the pilot station writes them (its own writer and scoreboard)."""
    from scenarios.pilot_station.episodes import write_scoreboard

    folder = root / "ender" / "thesis-ch7-3d-stationary"
    folder.mkdir(parents=True)
    outcomes = [("caught", 4.0 + k) for k in range(12)] + [("collision", None), ("timeout", None)]
    for k, (outcome, t) in enumerate(outcomes, start=1):
        (folder / f"episode-{k:04d}.json").write_text(json.dumps({
            "episode": k, "outcome": outcome, "time_to_catch_s": t, "mode": "stabilized",
            "seed": k - 1, "tlog": f"episode-{k:04d}.tlog"}))
    board = write_scoreboard(folder, "ender", "thesis/ch7-3d-stationary")
    assert [b["time_to_catch_s"] for b in board["best"]] == [4.0 + k for k in range(10)]


def test_human_rows_are_the_best_ten_of_every_episode_flown(tmp_path: Path) -> None:
    _human_episodes(tmp_path)
    cells = human_cells(tmp_path)
    c = cells["human:ender"]["stationary"]
    assert c["success_rate"] == pytest.approx(12 / 14)
    assert c["episodes"] == 14 and c["selected"] == "best 10 catches"
    assert (c["best_s"], c["worst_s"], c["median_s"]) == (4.0, 13.0, 8.5)
    assert "moving" not in cells["human:ender"]


def test_compare_json_direct_method_and_humans(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                ) -> None:
    _human_episodes(tmp_path / "pilots")
    out = tmp_path / "out"
    assert main(["compare", "--episodes", "2", "--methods", "direct,human,drl-2d", "--pilots",
                 str(tmp_path / "pilots"), "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    t3, t4 = result["tables"]["VII-3"], result["tables"]["VII-4"]
    # The direct method: every catch in the open, no catch with the obstacle drone between.
    assert t3["direct"]["stationary"]["success_rate"] == 1.0
    assert t3["direct"]["moving"]["success_rate"] == 1.0
    assert t4["direct"]["obstacle"]["success_rate"] == 0.0
    assert t4["direct"]["obstacle"]["best_s"] is None
    for cond in ("stationary", "moving"):
        c = t3["direct"][cond]
        assert c["episodes"] == 2 and len(c["times_s"]) == 2
        assert c["best_s"] <= c["median_s"] <= c["worst_s"] < 10.0
    assert t3["human:ender"]["stationary"]["best_s"] == 4.0
    assert "drl-2d" in result["skipped"]  # no DRL-2D checkpoint is shipped
    assert result["thesis"] == json.loads(json.dumps(THESIS))
    assert (out / "time_to_catch.png").stat().st_size > 10_000
    md = (out / "compare.md").read_text()
    assert "| direct | 100% / " in md and "| human:ender | 86% / 4.0 / 13.0 / 8.5 |" in md
    assert markdown(result) == md


def test_compare_rejects_unknown_methods(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", "--methods", "direct,telepathy", "--json"]) == 2
    assert "telepathy" in capsys.readouterr().err


def test_drl3d_row_flies_the_shipped_chapter7_policy_by_default(tmp_path: Path, capsys) -> None:
    """Without --drl-3d the DRL-3D row is pretrained:ch7-drl3d (it was Model-1, which never
    met an obstacle drone); behind the obstacle it catches where the direct method crashes
    (measured over seeds 0-99: 97 % against 0 %)."""
    from scenarios.compare import DEFAULT_DRL_3D
    from scenarios.training import resolve_source

    assert DEFAULT_DRL_3D == "pretrained:ch7-drl3d"
    assert Path(resolve_source(DEFAULT_DRL_3D)).is_file()
    assert main(["compare", "--episodes", "2", "--methods", "drl-3d,direct", "--out",
                 str(tmp_path), "--json"]) == 0
    tables = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["tables"]
    assert tables["VII-4"]["drl-3d"]["obstacle"]["success_rate"] == 1.0
    assert tables["VII-4"]["direct"]["obstacle"]["success_rate"] == 0.0
    assert tables["VII-3"]["drl-3d"]["stationary"]["success_rate"] == 1.0
