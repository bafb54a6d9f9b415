"""medor-eval: the CI smoke run, a killed run resumed without losing or repeating an episode, the same
C_0 and C_max for every method on a state, and reproducible Random and Oracle rows."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

SMALL = ["--categories", "Shirt", "--tasks", "flattening", "--actions", "1", "--candidates", "50",
         "--resolution", "0.03", "--move-steps", "20", "--settle-steps", "10"]


def eval_command(out, *args: str) -> list[str]:
    return [sys.executable, "-m", "medor_bringup.eval", "--out", str(out), *args]


def _cmdline(pid: str) -> str:
    try:
        return open(f"/proc/{pid}/cmdline", "rb").read().decode(errors="replace")
    except OSError:
        return ""


def results(out) -> list[dict]:
    path = out / "results.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval-smoke")
    run = subprocess.run(eval_command(out, "--smoke"), capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    return out, run.stdout


def test_the_smoke_run_writes_results_the_table_plots_and_strips(smoke):
    out, stdout = smoke
    rows = results(out)
    assert sorted(r["method"] for r in rows) == ["oracle", "random"]
    for row in rows:
        assert row["category"] == "Shirt" and row["task"] == "flattening" and row["state"] == 0
        assert len(row["metric"]) == len(row["ni"]) == 1 and row["c_max"] > row["c_0"] > 0
        assert row["c_0"] / row["c_max"] < 0.7  # the paper's filter of flattening test states
        assert {"perception_s", "finetune_s", "sampling_s", "rollouts_s", "scoring_s", "execution_s"} <= set(
            row["timings"][0])
        assert (out / "episodes" / f"{row['method']}-shirt-flattening-0.png").stat().st_size > 5000
    table = (out / "table.md").read_text()
    assert "| Shirt | Random |" in table and "| Shirt | Oracle (ground-truth mesh) |" in table
    assert "## Seconds" in table and "| Shirt | Random | 1 |" in table  # the speed report
    assert {r["method"]: r["planned_with"] for r in rows} == {"oracle": "xpbd, 50, discs", "random": "random, 1"}, rows
    assert (out / "ni_shirt.png").stat().st_size > 5000


def saved_coverage_0(out) -> list[float]:
    from medor_sim_bridge.episodes import load_test_states

    return [s.coverage_0 for s in load_test_states(out / "test_states" / "shirt-flattening.npz")]


def test_every_method_starts_from_the_same_c_0_and_c_max(smoke):
    rows = results(smoke[0])
    assert len({(r["c_0"], r["c_max"]) for r in rows}) == 1
    assert rows[0]["c_0"] == pytest.approx(saved_coverage_0(smoke[0])[0], rel=1e-3)  # the saved state's


def test_a_start_frame_of_another_state_is_refused_naming_the_state():
    from types import SimpleNamespace

    from medor_bringup.eval import check_start_coverage

    state = SimpleNamespace(coverage_0=0.084148)
    check_start_coverage(0.084148, state, 1)
    check_start_coverage(None, state, 1)  # canonicalization: no C_0
    check_start_coverage(0.05, SimpleNamespace(coverage_0=0.0), 1)  # a file that did not record it
    with pytest.raises(RuntimeError, match="test state 1: the reset's frame covers 0.052149"):
        check_start_coverage(0.052149, state, 1)  # test state 0's start, taken for state 1's (a resumed run)


def test_random_and_oracle_rows_are_reproducible(smoke, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(smoke[0] / "test_states", out / "test_states")
    run = subprocess.run(eval_command(out, "--smoke"), capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    first = {r["method"]: r["metric"] for r in results(smoke[0])}
    again = {r["method"]: r["metric"] for r in results(out)}
    assert again == first


def test_a_killed_evaluation_resumes_without_losing_or_repeating_an_episode(smoke, tmp_path):
    out = tmp_path / "resumed"
    shutil.copytree(smoke[0] / "test_states", out / "test_states")
    command = eval_command(out, *SMALL, "--methods", "random", "oracle", "--states", "1")
    first = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and first.poll() is None and len(results(out)) < 1:
        time.sleep(0.2)
    first.send_signal(signal.SIGKILL)  # its nodes get SIGTERM as it dies (processes._die_with_parent)
    first.wait()
    assert len(results(out)) == 1, "the kill came too late (or too early) to test a resume"
    time.sleep(3.0)
    left = [pid for pid in os.listdir("/proc") if pid.isdigit() and str(out) in _cmdline(pid)]
    assert not left, f"nodes of the killed run are still running: {left}"
    run = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "1 episodes to run (1 done before)" in run.stdout
    keys = [(r["method"], r["state"]) for r in results(out)]
    assert sorted(keys) == [("oracle", 0), ("random", 0)]
    assert [r["c_0"] for r in results(out)] == pytest.approx(saved_coverage_0(out)[:1] * 2, rel=1e-3)


def test_more_sampler_seeds_run_only_the_episodes_missing_on_two_graphs_and_record_their_seed(smoke, tmp_path,
                                                                                               capsys):
    """--sampler-seeds 3 on the smoke run's folder: its Oracle episode (seed 0, the state's index)
    counts as done; the seed-1000 and seed-2000 ones run, one on each worker's graph (one group cut
    in two); medor-compare averages the state's three pairs."""
    from medor_bringup.compare import main as compare_main

    out = tmp_path / "seeds"
    shutil.copytree(smoke[0] / "test_states", out / "test_states")
    shutil.copy(smoke[0] / "results.jsonl", out / "results.jsonl")
    run = subprocess.run(eval_command(out, *SMALL, "--methods", "oracle", "--states", "1", "--sampler-seeds", "3",
                                      "--workers", "2"), capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "2 episodes to run (2 done before)" in run.stdout
    assert "worker 1 on ROS domain" in run.stdout and "worker 2 on ROS domain" in run.stdout
    rows = results(out)
    assert sorted((r["method"], r.get("sampler_seed")) for r in rows) == [
        ("oracle", 0), ("oracle", 1000), ("oracle", 2000), ("random", 0)]
    assert len({r["c_0"] for r in rows}) == 1  # the same state under every seed
    for seed in (1000, 2000):
        assert (out / "episodes" / f"oracle-shirt-flattening-0-seed{seed}.png").stat().st_size > 5000
    assert "| Shirt | Oracle (ground-truth mesh) |" in run.stdout and "| 1 (3 episodes) |" in run.stdout
    capsys.readouterr()
    assert compare_main(["--a", str(out), "--b", str(out)]) == 0
    assert "| Shirt | flattening | 1 (3 pairs) | 1 |" in capsys.readouterr().out


def test_episodes_are_shared_by_group_and_one_large_group_between_graphs():
    from medor_bringup.evaluation import plan_episodes, share_episodes

    one_group = plan_episodes(["oracle"], ["Jumpsuit"], ["flattening"], 8, sampler_seeds=3)
    shares = share_episodes(one_group, 2)
    assert [len(s) for s in shares] == [12, 12] and shares[0] + shares[1] == one_group  # halves, in order
    assert [len(s) for s in share_episodes(one_group, 3)] == [12, 6, 6]
    groups = plan_episodes(["random", "oracle"], ["Shirt", "Trousers"], ["flattening"], 2)
    shares = share_episodes(groups, 2)  # 4 groups of 2: whole groups, 2 each
    assert [len(s) for s in shares] == [4, 4]
    assert all(len({(e.category, e.method) for e in s}) == 2 for s in shares)
    assert share_episodes(one_group[:1], 2) == [one_group[:1]] and share_episodes([], 2) == []


def test_sampler_seeds_are_planned_per_state_and_a_fixed_seed_gives_one(tmp_path):
    from medor_bringup.evaluation import ResultsStore, plan_episodes

    episodes = plan_episodes(["oracle"], ["Shirt"], ["flattening"], 2, sampler_seeds=3)
    assert [(e.state, e.seed) for e in episodes] == [(0, 0), (0, 1000), (0, 2000), (1, 1), (1, 1001), (1, 2001)]
    assert [e.seed for e in plan_episodes(["oracle"], ["Shirt"], ["flattening"], 2)] == [0, 1]  # as before
    assert [e.seed for e in plan_episodes(["oracle"], ["Shirt"], ["flattening"], 2, fixed_seed=7)] == [7, 7]
    with pytest.raises(ValueError, match="one sampler seed"):
        plan_episodes(["oracle"], ["Shirt"], ["flattening"], 2, sampler_seeds=2, fixed_seed=7)
    # rows from before the seed was recorded planned with the state's index: done for seed r = 0
    store = ResultsStore(tmp_path / "results.jsonl")
    store.append({"method": "oracle", "category": "Shirt", "task": "flattening", "state": 1, "ni": [0.1]})
    store.append({"method": "oracle", "category": "Shirt", "task": "flattening", "state": 0, "ni": [0.1],
                  "sampler_seed": 1000})
    done = {e.key for e in episodes} & store.done()
    assert done == {("oracle", "Shirt", "flattening", 1, 1), ("oracle", "Shirt", "flattening", 0, 1000)}


def test_sampler_seeds_with_one_seed_for_every_state_are_refused(tmp_path, capsys):
    from medor_bringup import eval as medor_eval

    with pytest.raises(SystemExit) as exited:
        medor_eval.main(["--out", str(tmp_path / "refused"), "--sampler-seeds", "2", "--planner-param", "seed:=5"])
    assert exited.value.code == 2 and "--sampler-seeds 2 with --planner-param seed:=5" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        medor_eval.main(["--out", str(tmp_path / "refused"), "--sampler-seeds", "0"])
    assert not (tmp_path / "refused").exists()


def test_test_states_made_under_other_physics_are_refused_naming_the_file(smoke, tmp_path):
    out = tmp_path / "bent"
    shutil.copytree(smoke[0] / "test_states", out / "test_states")
    run = subprocess.run(eval_command(out, "--smoke", "--bending-stiffness", "0"), capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 2, run.stdout + run.stderr
    assert "shirt-flattening.npz: test states made with bending_stiffness 1, this simulator has 0" in run.stderr
    assert not results(out)
    run = subprocess.run(eval_command(out, "--smoke", "--bending-rigidity", "2e-5"), capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 2, run.stdout + run.stderr
    assert "shirt-flattening.npz: test states made with bending_rigidity 0, this simulator has 2e-05" in run.stderr
    assert not results(out)


def test_candidates_beyond_the_dynamics_limits_end_the_run_at_once_naming_the_limit(smoke, tmp_path):
    # the dynamics service refuses 51 rollouts for good: planner_node publishes a REFUSED decision
    # and medor-eval stops (it used to retry every second and wait out the 900 s time-out)
    out = tmp_path / "refused"
    shutil.copytree(smoke[0] / "test_states", out / "test_states")
    begin = time.monotonic()
    run = subprocess.run(eval_command(out, *SMALL, "--methods", "oracle", "--states", "1",
                                      "--dynamics-param", "max_actions:=20"), capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 2, run.stdout + run.stderr
    assert "planner_node stopped planning at decision 0: the dynamics service refused the rollouts: " \
           "num_actions: 51 exceeds max_actions 20" in run.stderr, run.stderr
    assert "--dynamics-param max_actions:=N" in run.stderr
    assert not results(out)
    assert time.monotonic() - begin < 300, "the run waited for a time-out"


def test_an_interrupted_evaluation_says_how_to_resume_and_leaves_no_node(smoke, tmp_path):
    out = tmp_path / "interrupted"
    shutil.copytree(smoke[0] / "test_states", out / "test_states")
    run = subprocess.Popen(eval_command(out, "--smoke"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and run.poll() is None and not any(
            "medor_sim_bridge.sim_node" in _cmdline(pid) and str(out) in _cmdline(pid)
            for pid in os.listdir("/proc") if pid.isdigit()):
        time.sleep(0.2)
    time.sleep(2.0)  # into the episode
    run.send_signal(signal.SIGINT)
    stdout, stderr = run.communicate(timeout=120)
    assert run.returncode == 130, stdout + stderr
    assert "interrupted; the finished episodes are in" in stderr and "Traceback" not in stderr, stderr
    time.sleep(3.0)
    left = [pid for pid in os.listdir("/proc") if pid.isdigit() and str(out) in _cmdline(pid)]
    assert not left, f"nodes of the interrupted run are still running: {left}"


def test_the_speed_report_averages_episodes_and_decision_stages():
    from medor_bringup.evaluation import timing_markdown

    decision = {"perception_s": 1.0, "finetune_s": 0.5, "rollouts_s": 4.0, "scoring_s": 1.0, "execution_s": 2.0}
    rows = [{"category": "Shirt", "method": "medor", "seconds": s, "timings": [decision] * 3,
             "planned_with": "mujoco, 40, area"} for s in (30.0, 50.0)]
    rows.append({"category": "Trousers", "method": "random", "seconds": 600.0, "timings": [dict(decision)]})
    report = timing_markdown(rows, categories_for_estimate=5)
    assert "| Shirt | MEDOR | 2 | 40.0 | 1.00 | 0.50 | 4.00 | 1.00 | 2.00 | mujoco, 40, area |" in report
    assert "| Trousers | Random | 1 | 600.0 | 1.00 | 0.50 | 4.00 | 1.00 | 2.00 | - |" in report  # older results
    assert "- Shirt: 1 min of episodes" in report and "- Trousers: 10 min of episodes" in report
    assert "estimate for 5 categories with the same methods and states: 0.5 h" in report  # 5 x (80 + 600) / 2 s = 0.47 h


def test_a_category_runs_its_own_model_and_candidates_and_a_bad_entry_is_refused(tmp_path, monkeypatch, capsys):
    from medor_bringup import eval as medor_eval

    started = []
    monkeypatch.setattr(medor_eval, "start_node", lambda name, params, log_dir: started.append((name, params)))
    settings = medor_eval.EvalSettings(category_models={"Shirt": "mujoco"}, category_candidates={"Shirt": 40},
                                       shipped_models=False)
    for category in ("Shirt", "Trousers"):
        graph = medor_eval.Graph(tmp_path, category, "flattening", "oracle", settings, tmp_path)
        graph.start_planner(seed=0)
    models = [params["model"] for name, params in started if name == "dynamics_node"]
    candidates = [params["num_candidates"] for name, params in started if name == "planner_node"]
    assert models == ["mujoco", "xpbd"] and candidates == [40, 500]
    # chosen by flags, so the planner's shipped per-category choice (planner.yaml) is dropped
    assert all(params["flattening_models"] == '""' for name, params in started if name == "planner_node")

    started.clear()
    for method in ("oracle", "random", "ceiling"):
        graph = medor_eval.Graph(tmp_path, "Shirt", "flattening", method, medor_eval.EvalSettings(), tmp_path)
        graph.start_planner(seed=0)
    tables = [params.get("flattening_models") for name, params in started if name == "planner_node"]
    assert tables == [None, '""', '""']  # the shipped choice for MEDOR's rows, never for Random or the Ceiling

    for argv, says in [(["--category-model", "Sock=mujoco"], "CATEGORY one of"),
                       (["--category-model", "Shirt=physx"], "is not one of"),
                       (["--category-candidates", "Shirt=0"], "is not a valid value"),
                       (["--categories", "Shirt", "--category-model", "Shirt=mujoco"], "at most 128 candidates"),
                       # what planner_node would refuse, named as the node names it (its specs, its table parser)
                       (["--planner-param", "fold_probability:=1.5"], "'fold_probability' = 1.5"),
                       (["--planner-param", "fold_probability:=1"], "expected a number like the default 0.0"),
                       (["--planner-param", "pick_strategy:=edges"], "not one of ('bbox', 'corners')"),
                       (["--planner-param", "flattening_models:=Shirt=mujoco"], "flattening_models")]:
        with pytest.raises(SystemExit) as exited:  # refused before any state is made or node started
            medor_eval.main(["--out", str(tmp_path / "refused"), *argv])
        assert exited.value.code == 2 and says in capsys.readouterr().err, argv
    assert not (tmp_path / "refused").exists()


def test_the_results_name_what_planned_from_the_flags_or_the_shipped_table(tmp_path, monkeypatch):
    from medor_bringup import eval as medor_eval

    monkeypatch.setattr(medor_eval, "start_node", lambda name, params, log_dir: None)

    def planned(category, method="oracle", task="flattening", **settings):
        graph = medor_eval.Graph(tmp_path, category, task, method, medor_eval.EvalSettings(**settings), tmp_path)
        graph.start_planner(seed=0)
        return graph.planned_with

    # the shipped tables (planner.yaml): Shirt flattens with mujoco, 40 and area, the other categories
    # with XPBD, 500 and discs; canonicalization with XPBD and 500 everywhere (the goal-pull entries did
    # not hold: docs/planning.md)
    assert planned("Shirt") == "mujoco, 40, area" and planned("Shirt", method="medor") == "mujoco, 40, area"
    assert planned("Skirt") == "xpbd, 500, discs" and planned("Dress") == "xpbd, 500, discs"
    assert planned("Trousers") == "xpbd, 500, discs"
    for category in ("Shirt", "Trousers", "Dress"):
        assert planned(category, task="canonicalization") == "xpbd, 500"
    # a table given at run time replaces it
    table = {"flattening_models": "Dress=mujoco:40:area, Skirt=mujoco:40"}
    assert planned("Dress", planner_params=table) == "mujoco, 40, area"
    assert planned("Skirt", planner_params=table) == "mujoco, 40, discs"
    assert planned("Shirt", planner_params=table) == "xpbd, 500, discs"
    assert planned("Jumpsuit", planner_params={"flattening_reward": "area"}) == "xpbd, 500, area"
    assert planned("Dress", planner_params={"flattening_models": "Dress=xpbd:500:outward=1"}) == \
        "xpbd, 500, discs, 100% outward"
    assert planned("Jumpsuit", planner_params={"outward_probability": 0.5}) == "xpbd, 500, discs, 50% outward"
    assert planned("Trousers", planner_params={"outward_probability": 0.5}) == "xpbd, 500, discs, 50% outward"
    assert planned("Dress", planner_params={"flattening_models": "Dress=xpbd:500:folds=0.5"}) == \
        "xpbd, 500, discs, 50% at folds"
    assert planned("Jumpsuit", planner_params={"fold_probability": 1.0}) == "xpbd, 500, discs, 100% at folds"
    assert planned("Trousers", planner_params={"flattening_models": "Trousers=xpbd:500:rerank=mujoco/10"}) == \
        "xpbd, 500, discs, its best 10 again with mujoco"
    # pulls towards the goal (for flattening the flat pose fitted to the cloth)
    towards = {"goal_probability": 0.5}
    assert planned("Trousers", task="canonicalization", planner_params=towards) == "xpbd, 500, 50% towards the goal"
    assert planned("Jumpsuit", planner_params=towards) == "xpbd, 500, discs, 50% towards the goal"
    assert planned("Trousers", planner_params={**towards, "goal_pick_probability": 1.0}) == \
        "xpbd, 500, discs, 50% towards the goal (100% of them picking what lies most out of place)"
    assert planned("Trousers", planner_params={"goal_pick_probability": 1.0}) == "xpbd, 500, discs"  # no goal pulls
    # the VCD-style point-cloud mesh has no flat pose to fit: its flattening draws that share as other pulls
    assert planned("Trousers", method="vcd", planner_params=towards) == "xpbd, 500, discs"
    assert planned("Trousers", method="vcd", task="canonicalization", planner_params=towards) == \
        "xpbd, 500, 50% towards the goal"
    assert planned("Shirt", task="canonicalization", planner_params={
        "canonicalization_models": "Shirt=xpbd:500:goals=1"}) == "xpbd, 500, 100% towards the goal"
    # Random's one candidate follows the global shares (its table is cleared)
    assert planned("Trousers", method="random", planner_params={"fold_probability": 1.0}) == "random, 1, 100% at folds"
    assert planned("Skirt", method="random") == "random, 1" and planned("Skirt", method="ceiling") == \
        "the simulator, 20, discs"
    chosen = dict(category_models={"Skirt": "gnn"}, category_candidates={"Skirt": 300}, shipped_models=False)
    assert planned("Skirt", **chosen) == "gnn, 300, discs" and planned("Trousers", **chosen) == "xpbd, 500, discs"


def test_too_many_test_states_that_cannot_be_found_end_the_run_with_what_to_do(tmp_path, monkeypatch, capsys):
    from medor_bringup import eval as medor_eval
    from medor_sim_bridge.episodes import TestStateNotFoundError

    def cannot(*args, **kwargs):
        raise TestStateNotFoundError("Skirt state 2: no initial state with C_0 / C_max < 0.7 in 20 attempts (2 "
                                     "indices of Skirt flattening seed 0 yield no state, more than 1)")

    monkeypatch.setattr(medor_eval, "make_test_states", cannot)
    assert medor_eval.main(["--out", str(tmp_path), "--categories", "Skirt", "--methods", "oracle"]) == 2
    error = capsys.readouterr().err
    assert "Skirt state 2: no initial state" in error and "fewer --states or another --test-seed" in error


def test_a_planner_that_stopped_is_explained_by_why_it_stopped():
    from medor_bringup.eval import refused_message
    from medor_core.types import DecisionState, PlanningRefusedError

    refused = refused_message(PlanningRefusedError("planner_node stopped planning at decision 0: refused"))
    assert "--dynamics-param max_actions:=N" in refused
    failed = refused_message(PlanningRefusedError("planner_node stopped planning at decision 0: 3 decisions in a row "
                                                  "failed", DecisionState.FAILED))
    assert "dynamics_node's log" in failed and "max_actions" not in failed and "the same command resumes" in failed
