"""Presets to training configs, env factory, pretrained names (scenarios.training)."""

import numpy as np
import pytest

from agents.train import TrainConfig, with_overrides
from scenarios.training import make_env, resolve_source, thesis_overrides


def test_thesis_training_cases_map_onto_the_config():
    o = thesis_overrides("thesis/ch6-model1")
    assert o == {"total_steps": 48540, "replay.beta_steps": 48540,
                 "epsilon.anneal_steps": 15000, "epsilon.warmup_steps": 180,
                 "network.dueling": True, "replay.prioritized": True, "dqn.double": True}
    cfg = with_overrides(TrainConfig(), o)
    assert cfg.total_steps == 48540 and cfg.epsilon.anneal_steps == 15000
    assert cfg.dqn.lr == 0.00025 and cfg.dqn.target_update == 0.001  # Table C-1
    o6 = thesis_overrides("thesis/ch6-model6")
    assert o6["network.dueling"] is False
    o22 = thesis_overrides("thesis/ch5-case2.2")
    assert o22["total_steps"] == 50000 and o22["epsilon.anneal_steps"] == 10000
    assert o22["transfer.freeze"] == ("head",) and o22["replay.prioritized"] is False
    assert "transfer.replay" not in o22  # Chapter V transfers weights
    o2 = thesis_overrides("thesis/ch6-model2")  # Chapter VI Model-2: experiences, not weights
    assert (o2["transfer.weights"], o2["transfer.replay"]) == (False, True)


def test_make_env_and_bad_names():
    env = make_env("thesis/ch5-baseline")
    assert env.action_space.n == 3
    env.close()
    with pytest.raises(ValueError, match="not an environment preset"):
        make_env("hover")
    with pytest.raises(FileNotFoundError, match="no pretrained checkpoint"):
        resolve_source("pretrained:no-such-model")
    assert resolve_source("runs/x") == "runs/x"


def test_discrete_pursuit_expert_and_its_demonstrations():
    from agents.pilots import DiscretePursuitExpert
    from agents.train import evaluate
    from scenarios.training import expert_demonstrations

    env = make_env("thesis/ch6-model1")
    res = evaluate(DiscretePursuitExpert(env), env, 5, 0)
    env.close()
    assert res["success_rate"] == 1.0
    assert 6.0 <= res["mean_steps"] <= 12.0  # climbs the 1 m, then flies at it (thesis: 8.98)
    demos = expert_demonstrations("thesis/ch6-model1", 3)
    assert len(demos) >= 3 * 6
    assert set(np.unique(demos.action).tolist()) <= {0, 1, 2, 3, 4}
    assert 4 in demos.action  # it climbs


def test_detour_waypoint_sidesteps_a_drone_on_the_line_only():
    from agents.pilots import detour_waypoint

    pos, target = (0.0, 0.0, -4.0), (10.0, 0.0, -5.0)
    # Nothing near the line, or the drone behind / beyond the target: fly at the target.
    assert detour_waypoint(pos, target, [(5.0, 3.0, -4.5)], 1.6) == target
    assert detour_waypoint(pos, target, [(-2.0, 0.0, -4.5)], 1.6) == target
    assert detour_waypoint(pos, target, [(12.0, 0.0, -4.5)], 1.6) == target
    assert detour_waypoint(pos, target, [(5.0, 0.0, -12.0)], 1.6) == target  # far above
    # On the line, a little right of it: the waypoint is beside it on the left, at its height.
    n, e, d = detour_waypoint(pos, target, [(5.0, 0.2, -4.5)], 1.6)
    assert n == pytest.approx(5.0) and e == pytest.approx(0.2 - 2.0) and d == -4.5
    # The nearer of two drones on the line is the one gone round first.
    assert detour_waypoint(pos, target, [(7.0, -0.1, -4.5), (3.0, -0.1, -4.5)],
                           1.6)[0] == pytest.approx(3.0)


def test_expert_goes_round_the_obstacle_drone_the_direct_rule_flies_into():
    """thesis/ch7-3d-obstacle: the detour makes DQfD demonstrations of the Figure VII-10
    manoeuvre; without it (clearance 0) the discrete expert crashes like the direct method."""
    from agents.pilots import DiscretePursuitExpert
    from agents.train import evaluate

    env = make_env("thesis/ch7-3d-obstacle")
    try:
        straight = evaluate(DiscretePursuitExpert(env, clearance_m=0.0), env, 3, 0)
        detour = evaluate(DiscretePursuitExpert(env), env, 3, 0)
    finally:
        env.close()
    assert straight["success_rate"] == 0.0  # measured: every episode a drone crash
    assert detour["success_rate"] == 1.0  # measured 20 of 20 (seeds 7000-7019), 18.8 steps


def test_train_with_expert_demonstrations_cli(tmp_path, capsys):
    from scenarios.cli import main

    out = tmp_path / "run"
    assert main(["train", "thesis/ch6-model2", "--out", str(out), "--steps", "30",
                 "--demos", "2", "--pretrain_steps", "5", "--eval_interval", "0",
                 "--eval_episodes", "1", "--no-progress", "--no-save_replay"]) == 0
    import json

    cfg = json.loads((out / "config.json").read_text())
    assert cfg["dqn"]["dqfd"] is True  # demonstrations switch DQfD on
    # Model-2 takes Model-3's experiences in the thesis: without --from the user is told
    err = capsys.readouterr().err
    assert "starts from a run of thesis/ch6-model3" in err and "trains from scratch" in err
    assert cfg["transfer"]["from_run"] is None


def test_train_demos_from_two_scenarios_and_kept_evaluation_checkpoints(tmp_path, capsys):
    """``--demos N@SCENARIO`` adds the expert's episodes of another preset (their own reset
    seeds and episode ids); ``--keep_eval_checkpoints`` keeps one checkpoint per evaluation."""
    import json

    from agents.checkpoint import load_checkpoint
    from scenarios.cli import main
    from scenarios.training import expert_demonstrations

    out = tmp_path / "run"
    assert main(["train", "thesis/ch6-model1", "--out", str(out), "--steps", "24",
                 "--demos", "2", "--demos", "1@thesis/ch7-3d-stationary", "--pretrain_steps", "2",
                 "--eval_interval", "12", "--eval_episodes", "1", "--keep_eval_checkpoints",
                 "--no-progress", "--no-save_replay", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    own = expert_demonstrations("thesis/ch6-model1", 2)
    other = expert_demonstrations("thesis/ch7-3d-stationary", 1, seed=5_100_000,
                                  first_episode_id=-900_000)
    assert len(own.action) > 0 and len(other.action) > 0
    assert summary["demonstrations"] == len(own.action) + len(other.action)
    assert set(other.episode_id.tolist()) == {-900_000}
    kept = sorted(p.name for p in (out / "checkpoints").glob("eval-*.pt"))
    evals = (out / "evaluations.csv").read_text().splitlines()[1:]
    steps = [int(row.split(",")[0]) for row in evals]
    assert len(set(steps)) == len(steps) >= 1  # one evaluation per step, however long an episode
    assert kept == [f"eval-{s:09d}.pt" for s in steps]
    assert load_checkpoint(out / "checkpoints" / kept[0])["loop"]["step"] == steps[0]


def test_train_rejects_bad_demos(tmp_path, capsys):
    from scenarios.cli import main

    for bad in (["--demos"], ["--demos", "0"], ["--demos", "x@thesis/ch6-model1"]):
        assert main(["train", "thesis/ch6-model2", "--out", str(tmp_path / "r"), *bad]) == 2
        assert "--demos needs" in capsys.readouterr().err
    # The detector presets see 84 x 84, Model-1 256 x 144: named before anything is flown.
    assert main(["train", "thesis/ch6-model1", "--out", str(tmp_path / "r"),
                 "--demos", "1@thesis/ch6-model2"]) == 2
    err = capsys.readouterr().err
    assert "1@thesis/ch6-model2" in err and "(1, 84, 84)" in err and "(1, 144, 256)" in err
    assert not (tmp_path / "r").exists()


def test_navigation_guard_keeps_a_drone_blind_pilot_off_a_random_drone():
    """Chapter IV DQfD demonstrator: a pilot blind to the random drones (2 m/s along +x, down
    the road) flies into one on this seed at step 15; with the guard it passes it (and leaves
    the geofence much later, being no navigator). With the earlier pretrained:ch4-nav as base:
    3 of 30 seeds from 2,000,000 ended in a drone crash, 0 of 30 with the guard."""
    from agents.pilots import NavigationGuardExpert
    from scenarios.training import load_policy

    env = make_env("thesis/ch4-nav-2drones")
    nav = env.unwrapped

    def blind(obs):
        return 0 if nav._cmd_vel[0] < 2.0 else 4

    try:
        outcomes = {}
        for name, pilot in (("blind", blind),
                            ("guard", NavigationGuardExpert(env, blind, 2.0, 1.2))):
            obs, info = env.reset(seed=6)
            done = False
            while not done:
                obs, _, terminated, truncated, info = env.step(pilot(obs))
                done = terminated or truncated
            outcomes[name] = (info["outcome"], info.get("crash_category"), info["step"])
    finally:
        env.close()
    assert outcomes["blind"][:2] == ("crash", "drone")
    assert outcomes["guard"][1] != "drone" and outcomes["guard"][2] > outcomes["blind"][2]
    base = load_policy("pretrained:ch4-nav", "thesis/ch4-nav-2drones")
    with pytest.raises(ValueError, match="navigation env only"):
        c3d = make_env("thesis/ch6-model1")
        try:
            NavigationGuardExpert(c3d, base)
        finally:
            c3d.close()


def test_navigation_demonstrations_need_a_base_policy(tmp_path, capsys):
    from scenarios.cli import main

    assert main(["train", "thesis/ch4-nav-2drones", "--out", str(tmp_path / "r"),
                 "--demos", "1"]) == 2
    assert "navigation demonstrations fly a base policy" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
