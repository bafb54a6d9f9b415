"""``medor-eval``: the paper's Table 1 in one resumable command, every method on the same test states.

For each chosen category and task it makes (once, saved under ``<out>/test_states``) a fixed set of
test states from garment seeds never trained on (``--test-seed`` 20: garment seeds from 2 000 000;
training uses the seeds below 1 000 000 and, for the dynamics, 3 000 000 and up (``medor-collect
--seed 3``); perception's held-out frames 1 000 000 and up); flattening
states keep C_0 / C_max < 0.7 (paper). Then it drives the node graph, one process per node, for
every method on the very same states:

- ``random``: the planner's sampler, one candidate, no no-op (ground-truth mesh for its pick);
- ``vcd``: the visible point cloud as the graph (perception_node ``method: vcd``), same dynamics
  and planner;
- ``medor_noft``: perception without test-time fine-tuning;
- ``medor``: perception with it;
- ``oracle``: the simulator's ground-truth planning mesh;
- ``ceiling``: the ground-truth mesh and the simulator itself as the dynamics (``/sim/predict_rollouts``,
  ``--ceiling-candidates`` candidates, each run in a copy of the simulation from the current state).

An episode: reset sim_node to the test state, wait for the mesh the method plans on to show the
reset frame, start planner_node (its sampler seeded by the state's index; with ``--sampler-seeds N``
each state runs N episodes, seeded by the index + 1000 x r, r = 0 .. N - 1, since one state's NI
moves with the seed alone by 0.17, standard deviation), then after each finished decision read the
simulator's full mesh at the frame the result names and compute the task metric and NI; stop the
planner after ``--actions`` (or early at NI >= 0.95 with ``--early-stop``, the reference code's
rule; later columns repeat the last value). Each episode's line is appended to ``results.jsonl``
(locked, fsynced) with the per-decision timings (perception, fine-tuning, sampling, rollouts,
scoring, execution); a restart skips the episodes there. ``--workers N`` runs N graphs in parallel,
each on its own ROS domain (with fewer (category, task, method) groups than workers, the largest
are cut between graphs), and makes the test states in N processes (the same states). Methods
that need a perception model the category lacks are reported as missing. Outputs:
``results.jsonl``, ``table.md`` (the paper's layout, its numbers beside ours), ``ni_<category>.png``,
``episodes/<method>-<category>-<task>-<state>[-seed<S>].png`` (depth strips; the seed named where it is not
the state's index).
``--smoke``: one Shirt flattening state, one action, Random and Oracle, XPBD and small settings.
Without ``--model``, ``--candidates`` and ``--category-*`` the planner runs its shipped
per-category tables (planner.yaml's ``flattening_models``: shipped ``Shirt=mujoco:40:area``,
XPBD with 500 and ``discs`` for the other categories; for canonicalization XPBD with 500 for every
category; docs/planning.md; a ``--planner-param flattening_models:=...`` replaces it; the Seconds
table's "planned with" names what each row ran). ``--model`` and
``--candidates`` instead hold for every category unless ``--category-model CATEGORY=MODEL`` and ``--category-candidates
CATEGORY=N`` give one its own (each (category, task, method) has a graph of its own, so a
category's dynamics_node runs its model). Random and the Ceiling take no per-category choice.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # imported where used: medor_planner loads torch, its node rclpy
    from medor_planner.planner import PlannerConfig

from medor_bringup.evaluation import (
    METHOD_LABELS,
    METHODS,
    NEEDS_PERCEPTION_MODEL,
    Episode,
    EpisodeResult,
    ResultsStore,
    by_graph,
    normalized_improvement,
    plan_episodes,
    sampler_seeds_of,
    share_episodes,
    plot_ni,
    table_markdown,
    timing_markdown,
)
from medor_bringup.processes import NodeProcess, parse_node_params, start_node, stop_nodes
from medor_core.atomic import write_atomically
from medor_core.domain import claim_domain
from medor_core.service_calls import call_until_answered
from medor_sim_bridge.world import DEFAULT_BENDING_STIFFNESS

#: Garment seeds of the test states: seed * 100 000 + index (episodes.generate_test_state).
TEST_SEED = 20
EARLY_STOP_NI = 0.95


@dataclass(frozen=True)
class EvalSettings:
    """What the graph runs with (the same for every method, but what defines the method)."""

    actions: int = 3
    candidates: int = 500
    ceiling_candidates: int = 20
    model: str = "xpbd"
    checkpoint: str = ""
    category_models: dict = field(default_factory=dict)  # category -> dynamics model, overriding ``model``
    category_candidates: dict = field(default_factory=dict)  # category -> candidates, overriding ``candidates``
    # the planner keeps its shipped per-category models (planner.yaml's flattening_models); False when
    # --model, --candidates or --category-* choose instead
    shipped_models: bool = True
    resolution: float = 0.018
    move_steps: int = 50
    settle_steps: int = 30
    bending_stiffness: float = DEFAULT_BENDING_STIFFNESS  # sim_node's MuJoCo bending springs, N/m (the test states
    # are made with it)
    bending_rigidity: float = 0.0  # sim_node's MuJoCo linear bending, N m (0 = off; the test states too)
    early_stop: bool = False
    timeout_s: float = 900.0
    perception_params: dict = field(default_factory=dict)
    dynamics_params: dict = field(default_factory=dict)
    planner_params: dict = field(default_factory=dict)

    def model_for(self, category: str) -> str:
        return self.category_models.get(category, self.model)

    def candidates_for(self, category: str) -> int:
        return int(self.category_candidates.get(category, self.candidates))


def parse_category_values(items: list[str], parser, flag: str, convert, choices=None) -> dict:
    """``CATEGORY=VALUE`` items of ``flag`` as {category: convert(VALUE)}; a bad one is a usage error."""
    from medor_core.types import CATEGORIES

    values = {}
    for item in items:
        category, separator, text = item.partition("=")
        if not separator or category not in CATEGORIES:
            parser.error(f"{flag} {item!r}: expected CATEGORY=VALUE, CATEGORY one of {', '.join(CATEGORIES)}")
        try:
            value = convert(text)
        except ValueError:
            parser.error(f"{flag} {item!r}: {text!r} is not a valid value")
        if choices is not None and value not in choices:
            parser.error(f"{flag} {item!r}: {text!r} is not one of {', '.join(choices)}")
        values[category] = value
    return values


def check_mujoco_candidates(settings: EvalSettings, categories, parser) -> None:
    """The ``mujoco`` model refuses requests above its ``mujoco_max_candidates``: say so before any run."""
    from medor_dynamics.physics_model import PhysicsModelConfig

    limit = int(settings.dynamics_params.get("mujoco_max_candidates", PhysicsModelConfig.max_candidates))
    for category in categories:
        if settings.model_for(category) == "mujoco" and settings.candidates_for(category) > limit:
            parser.error(f"{category}: the mujoco model takes at most {limit} candidates (mujoco_max_candidates), "
                         f"got {settings.candidates_for(category)}: use --category-candidates {category}=40 "
                         "or --candidates 40")


def test_state_file(out: Path, category: str, task: str) -> Path:
    return out / "test_states" / f"{category.lower()}-{task}.npz"


def make_test_states(out: Path, categories, tasks, count: int, seed: int, resolution: float,
                     bending_stiffness: float = EvalSettings.bending_stiffness, workers: int = 1,
                     bending_rigidity: float = EvalSettings.bending_rigidity) -> None:
    """Generate the missing test-state files (atomic; the same seed gives the same states, with any
    number of ``workers`` processes; an index that yields no state is passed over for the next unused
    one; the states found and indices passed over are kept in ``<file>.found/`` until the file is
    whole, so that a failure costs nothing found on the next run). A file made under
    another ``bending_stiffness`` or ``bending_rigidity`` is refused: its states would not be at rest
    in this simulator."""
    from medor_core.camera import PinholeCamera
    from medor_sim_bridge.episodes import (TestStateSpec, load_test_states, make_test_states_in_parallel,
                                           physics_mismatch, save_test_states)
    from medor_sim_bridge.world import WorldConfig

    for category in categories:
        for task in tasks:
            path = test_state_file(out, category, task)
            if path.exists():
                saved = load_test_states(path)
                mismatch = physics_mismatch(path, saved, bending_stiffness, bending_rigidity)
                if mismatch:
                    raise ValueError(f"{mismatch}: use another --out")
                if len(saved) >= count:
                    continue
            path.parent.mkdir(parents=True, exist_ok=True)
            spec = TestStateSpec(category, task, count, seed, resolution)
            kept = path.with_name(path.stem + ".found")  # the states found so far, kept through a failure
            states = make_test_states_in_parallel(WorldConfig.with_bending("mujoco", bending_stiffness, bending_rigidity),
                                                  PinholeCamera.top_down(), spec, workers,
                                                  progress=f"test states {category} {task}", keep_dir=kept)
            save_test_states(path, states)
            shutil.rmtree(kept, ignore_errors=True)


def missing_methods(methods, categories, tasks) -> dict[tuple, str]:
    """(category, task, method) -> why it cannot run (no perception model of the category)."""
    from medor_perception.perception_node import configured_checkpoint

    missing = {}
    for category in categories:
        if configured_checkpoint(category) is None:
            for method in methods:
                if method in NEEDS_PERCEPTION_MODEL:
                    for task in tasks:
                        missing[(category, task, method)] = f"no perception model of {category}"
    return missing


# --- one worker: graphs and episodes ---------------------------------------------------------------

#: A reset to a saved test state takes seconds; without an answer after this long it is sent again
#: (Fast DDS may drop the first answers of a fresh node: medor_core.service_calls).
RESET_ATTEMPT_S = 30.0


def check_alive(nodes: list[NodeProcess], what: str) -> None:
    """Raises RuntimeError naming the first of ``nodes`` that exited, and its output."""
    for n in nodes:
        if n.exited():
            raise RuntimeError(f"{n.name} exited ({n.process.returncode}) waiting for {what}:\n{n.tail()}")


class Watcher:
    """The runner's own node: the reset client and what it needs to see of the graph."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticStatus
        from medor_msgs.msg import ClothMesh as ClothMeshMsg
        from medor_msgs.msg import PlannerDecision
        from medor_msgs.srv import ResetEpisode
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import CameraInfo, Image

        from medor_core import codecs, qos, topics

        self.codecs = codecs
        self.node = rclpy.create_node("medor_eval")
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.full, self.planning, self.perceived, self.images = {}, {}, {}, {}
        self.info = None
        self.decisions, self.timings = [], {}
        stamp = lambda msg: codecs.stamp_from_msg(msg.header.stamp)  # noqa: E731
        self.node.create_subscription(ClothMeshMsg, topics.CLOTH_FULL_TOPIC,
                                      lambda m: self.full.__setitem__(stamp(m), m), qos.LATCHED_STATE_QOS)
        self.node.create_subscription(ClothMeshMsg, topics.CLOTH_STATE_TOPIC,
                                      lambda m: self.planning.__setitem__(stamp(m), m), qos.LATCHED_STATE_QOS)
        self.node.create_subscription(ClothMeshMsg, topics.MESH_TOPIC,
                                      lambda m: self.perceived.__setitem__(stamp(m), m), qos.LATCHED_STATE_QOS)
        self.node.create_subscription(Image, topics.DEPTH_IMAGE_TOPIC,
                                      lambda m: self.images.__setitem__(stamp(m), m), qos.DEPTH_IMAGE_QOS)
        self.node.create_subscription(CameraInfo, topics.CAMERA_INFO_TOPIC, lambda m: setattr(self, "info", m),
                                      qos.LATCHED_STATE_QOS)
        self.node.create_subscription(PlannerDecision, topics.DECISION_TOPIC,
                                      lambda m: self.decisions.append(codecs.planner_decision_from_msg(m)),
                                      qos.EVENT_QOS)
        self.node.create_subscription(DiagnosticStatus, topics.PERCEPTION_TIMING_TOPIC, self.on_timing, qos.EVENT_QOS)
        self.reset = self.node.create_client(ResetEpisode, topics.RESET_SERVICE)

    def on_timing(self, msg) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        if "stamp_ns" in values:
            self.timings[int(values["stamp_ns"])] = {k: float(v) for k, v in values.items() if k.endswith("_s")}

    def wait(self, condition, what: str, timeout: float, nodes: list[NodeProcess]) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            check_alive(nodes, what)
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out waiting for {what}")
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


class Graph:
    """The long-lived nodes of one (category, task, method): sim_node, dynamics_node, perception_node."""

    def __init__(self, out: Path, category: str, task: str, method: str, settings: EvalSettings, log_dir: Path):
        self.category, self.task, self.method, self.settings = category, task, method, settings
        self.log_dir = log_dir
        sim = {"category": category, "task": task, "initial_state_mode": "test_set", "resolution": settings.resolution,
               "test_state_file": test_state_file(out, category, task), "move_steps": settings.move_steps,
               "bending_stiffness": settings.bending_stiffness, "bending_rigidity": settings.bending_rigidity,
               "settle_steps": settings.settle_steps}
        self.nodes = [start_node("sim_node", sim, log_dir)]
        if method != "ceiling":
            self.nodes.append(start_node("dynamics_node", {"model": settings.model_for(category),
                                                           "checkpoint": settings.checkpoint or '""',
                                                           # the mujoco model runs sim_node's cloth
                                                           "mujoco_bending_stiffness": settings.bending_stiffness,
                                                           "mujoco_bending_rigidity": settings.bending_rigidity,
                                                           **settings.dynamics_params}, log_dir))
        if method in ("vcd", "medor_noft", "medor"):
            params = {"category": category, **settings.perception_params}
            if method == "vcd":
                params["method"] = "vcd"
            if method == "medor_noft":
                params["finetune_iterations"] = 0
            self.nodes.append(start_node("perception_node", params, log_dir))
        self.planner: NodeProcess | None = None
        self.planned_with = ""

    @property
    def mesh_topic(self) -> str:
        from medor_core.topics import CLOTH_STATE_TOPIC, MESH_TOPIC

        return MESH_TOPIC if self.method in ("vcd", "medor_noft", "medor") else CLOTH_STATE_TOPIC

    def start_planner(self, seed: int) -> None:
        from medor_core.topics import SIM_ROLLOUTS_SERVICE

        settings = self.settings
        params = {"mesh_topic": self.mesh_topic, "task": self.task, "seed": seed, "max_actions": settings.actions,
                  "method": self.method, "num_candidates": settings.candidates_for(self.category),
                  "goal_timeout_s": settings.timeout_s, "rollouts_timeout_s": settings.timeout_s}
        if not settings.shipped_models or self.method in ("random", "ceiling"):
            params[f"{self.task}_models"] = '""'  # every category: the graph's model and these candidates
        params.update(settings.planner_params)
        if self.method == "random":
            params.update(num_candidates=1, include_noop=False)
        if self.method == "ceiling":
            params.update(num_candidates=settings.ceiling_candidates, rollouts_service=SIM_ROLLOUTS_SERVICE)
        self.planned_with = planned_with(self.category, self.task, self.method, params, settings)
        self.planner = start_node("planner_node", params, self.log_dir)

    def stop_planner(self) -> None:
        if self.planner is not None:
            stop_nodes([self.planner])
            self.planner = None

    def processes(self) -> list[NodeProcess]:
        return self.nodes + ([self.planner] if self.planner else [])

    def close(self) -> None:
        self.stop_planner()
        stop_nodes(self.nodes)


def planner_config(task: str, planner_params: dict) -> PlannerConfig:
    """The PlannerConfig planner_node starts with for ``task`` given the overrides ``planner_params``
    (``-p name:=value``, over its installed planner.yaml), read as the node reads them (its parameter
    specs, its ``loop_config``): a value the node would refuse raises ParameterError, naming it."""
    import yaml

    from medor_core.parameters import command_line_value, resolve_parameters
    from medor_core.paths import package_config
    from medor_planner.planner_node import PARAMETERS, PlannerNode

    shipped_file = package_config("medor_planner", "planner.yaml")
    shipped = yaml.safe_load(shipped_file.read_text())["planner_node"]["ros__parameters"]
    overrides = {name: command_line_value(value) for name, value in planner_params.items()}
    values = resolve_parameters(PARAMETERS, [(str(shipped_file), shipped), ("the episode", {"task": task}),
                                             ("medor-eval's -p overrides (--planner-param and its own)", overrides)])
    return PlannerNode.loop_config(values).planner


def planned_with(category: str, task: str, method: str, planner_params: dict, settings: EvalSettings) -> str:
    """What planner_node started with the overrides ``planner_params`` (:func:`planner_config`) plans
    the category with: "MODEL, CANDIDATES", for flattening ", REWARD", ", P% outward" when its places
    are pulled outward, ", P% at folds" when its picks are at fold edges and ", P% towards the goal"
    when its pulls head for the goal (" (Q% of them picking what lies most out of place)" with goal
    picks), ", its best K again with MODEL" for a cascade, e.g. "mujoco, 40, area";
    the results name it, since the shipped per-category table may choose (Random's one candidate
    follows the global shares, not the table's). The VCD-style flattening rows never say "towards the
    goal": their point-cloud mesh has no canonical coordinates to fit a flat pose to, so that share
    is drawn as the other pulls (``planner.sample_candidates``)."""
    planner = planner_config(task, planner_params)
    if method == "ceiling":
        model = "the simulator"
    elif method == "random":
        model = "random"
    else:
        model = planner.model_for(category) or str(settings.dynamics_params.get("model", settings.model_for(category)))
    sampler = planner.sampler_for(category)
    reward = planner.reward_for(category)
    towards = ""
    if sampler.goal_probability > 0 and not (method == "vcd" and task == "flattening"):
        towards = f", {sampler.goal_probability:.0%} towards the goal" + (
            f" ({sampler.goal_pick_probability:.0%} of them picking what lies most out of place)"
            if sampler.goal_pick_probability > 0 else "")
    rerank = planner.rerank_for(category) if method not in ("ceiling", "random") else None
    return (f"{model}, {sampler.num_candidates}" + (f", {reward}" if task == "flattening" and method != "random" else "")
            + (f", its best {rerank[1]} again with {rerank[0]}" if rerank else "")
            + (f", {sampler.outward_probability:.0%} outward" if sampler.outward_probability > 0 else "")
            + (f", {sampler.fold_probability:.0%} at folds" if sampler.fold_probability > 0 else "") + towards)


def check_start_coverage(c_0: float | None, state, index: int) -> None:
    """Raises RuntimeError when the coverage of an episode's first frame is not its saved test state's
    (``state.coverage_0``; 0 in files that did not record it): the frame was of another state."""
    if c_0 is not None and state.coverage_0 > 0 and not np.isclose(c_0, state.coverage_0, rtol=1e-3):
        raise RuntimeError(f"test state {index}: the reset's frame covers {c_0:.6f} m^2, the saved state "
                           f"{state.coverage_0:.6f} m^2: the frame is not of the state asked for")


def run_episode(watcher: Watcher, graph: Graph, episode: Episode, state, out: Path) -> EpisodeResult:
    """One episode on a running graph; ``state``: the TestState (goals, C_max)."""
    from medor_msgs.srv import ResetEpisode

    from medor_core.depth_strip import write_depth_strip
    from medor_core.metrics import canonical_distance, projected_area
    from medor_core.types import finished_decisions

    codecs = watcher.codecs
    settings = graph.settings
    begin = time.monotonic()
    # sim_node stamps its frames with the system clock and publishes one at start-up (before it serves
    # resets) and one per reset or action: the reset's frame is the first stamped after this request.
    # (The newest frame received so far is no bound: the latched start-up frame may arrive after it
    # was looked at and be taken for the reset's, as it was in a resumed run whose first episode was
    # not the start-up state: its C_0 was that state's.)
    requested_ns = time.time_ns()
    request = ResetEpisode.Request(category=episode.category, task=episode.task, initial_state_mode="test_set",
                                   test_state_index=episode.state)
    answer = call_until_answered(watcher.executor, watcher.reset, lambda: request, settings.timeout_s, RESET_ATTEMPT_S,
                                 check=lambda: check_alive(graph.processes(), "the reset"))
    if answer is None:
        raise RuntimeError("timed out waiting for the reset")
    if not answer.success:
        raise RuntimeError(f"reset to test state {episode.state} failed: {answer.message}")
    watcher.wait(lambda: max(watcher.full, default=-1) > requested_ns, "the reset frame", settings.timeout_s,
                 graph.processes())
    reset_stamp = min(stamp for stamp in watcher.full if stamp > requested_ns)
    planned_on = watcher.perceived if graph.mesh_topic.startswith("/medor") else watcher.planning
    watcher.wait(lambda: reset_stamp in planned_on, f"the mesh of the reset frame on {graph.mesh_topic}",
                 settings.timeout_s, graph.processes())

    def metric_at(stamp: int) -> float:
        full = codecs.cloth_mesh_from_msg(watcher.full[stamp])
        if episode.task == "flattening":
            return projected_area(full.positions, full.faces)
        return canonical_distance(full.positions, state.goals)

    first = codecs.cloth_mesh_from_msg(watcher.full[reset_stamp])
    c_0 = projected_area(first.positions, first.faces) if episode.task == "flattening" else None
    d_0 = canonical_distance(first.positions, state.goals) if episode.task == "canonicalization" else None
    c_max = float(state.coverage_max) if episode.task == "flattening" else None
    check_start_coverage(c_0, state, episode.state)
    watcher.decisions.clear()
    graph.start_planner(seed=episode.seed)
    metrics, nis, outcomes, timings, stamps = [], [], [], [], [reset_stamp]
    early = False
    try:
        for k in range(settings.actions):
            finished = lambda: finished_decisions(watcher.decisions)  # noqa: E731
            watcher.wait(lambda: len(finished()) > k, f"the end of action {k + 1}", settings.timeout_s,
                         graph.processes())
            decision = finished()[k]
            stamp = decision.first_frame_stamp_ns
            watcher.wait(lambda: stamp in watcher.full, "the frame after the action", settings.timeout_s,
                         graph.processes())
            value = metric_at(stamp)
            metrics.append(value)
            nis.append(normalized_improvement(episode.task, value, c_0 or np.nan, c_max or np.nan, d_0 or np.nan))
            outcomes.append(f"{decision.state.name.lower()}/{decision.outcome.name.lower()}")
            perception = watcher.timings.get(decision.stamp_ns, {})
            timings.append({"perception_s": perception.get("network_s", 0.0) + perception.get("extraction_s", 0.0),
                            "finetune_s": perception.get("finetune_s", 0.0), "sampling_s": decision.sampling_s,
                            "rollouts_s": decision.rollouts_s, "scoring_s": decision.scoring_s,
                            "execution_s": decision.execution_s})
            stamps.append(stamp)
            if settings.early_stop and nis[-1] >= EARLY_STOP_NI and k + 1 < settings.actions:
                early = True
                metrics += [value] * (settings.actions - k - 1)
                nis += [nis[-1]] * (settings.actions - k - 1)
                break
    finally:
        graph.stop_planner()
    if watcher.info is not None:
        frames = [codecs.depth_from_image_msg(watcher.images[s], watcher.info) for s in stamps if s in watcher.images]
        actions = [d.action for d in watcher.decisions if d.state.is_final][: len(frames) - 1]
        titles = ["start"] + [f"after {k + 1}: NI {ni:+.2f}" for k, ni in enumerate(nis[: len(frames) - 1])]
        seeded = "" if episode.seed == episode.state else f"-seed{episode.seed}"
        name = f"{episode.method}-{episode.category.lower()}-{episode.task}-{episode.state}{seeded}.png"
        strip = out / "episodes" / name
        strip.parent.mkdir(parents=True, exist_ok=True)
        write_depth_strip(strip, frames, actions, titles, f"{METHOD_LABELS[episode.method]}: {episode.category} "
                                                          f"{episode.task}, test state {episode.state}"
                                                          + (f", sampler seed {episode.seed}" if seeded else ""))
    return EpisodeResult(method=episode.method, category=episode.category, task=episode.task, state=episode.state,
                         metric=[float(m) for m in metrics], ni=[float(n) for n in nis], c_0=c_0, c_max=c_max, d_0=d_0,
                         outcomes=outcomes, timings=timings, seconds=time.monotonic() - begin, early_stop=early,
                         planned_with=graph.planned_with, garment_seed=int(state.garment_seed),
                         sampler_seed=episode.seed)


def run_worker(out: Path, episodes: list[Episode], settings: EvalSettings, progress: bool = True) -> None:
    """Run ``episodes`` (this process's ROS domain), a graph per (category, task, method) group."""
    import rclpy
    from tqdm import tqdm

    from medor_sim_bridge.episodes import load_test_states

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    store = ResultsStore(out / "results.jsonl")
    log_dir = Path(tempfile.mkdtemp(prefix="medor-eval-"))
    rclpy.init(args=sys.argv[:1])
    watcher = Watcher()
    bar = tqdm(total=len(episodes), unit="episode", disable=not progress)
    try:
        for (category, task, method), group in by_graph(episodes).items():
            states = load_test_states(test_state_file(out, category, task))
            graph = Graph(out, category, task, method, settings, log_dir)
            try:
                watcher.wait(lambda: watcher.reset.service_is_ready(), "sim_node", settings.timeout_s, graph.nodes)
                for episode in group:
                    bar.set_description(f"{method} {category} {task} {episode.state} seed {episode.seed}")
                    result = run_episode(watcher, graph, episode, states[episode.state], out)
                    store.append(result.to_json())
                    bar.update(1)
            finally:
                graph.close()
    finally:
        bar.close()
        watcher.close()
        rclpy.try_shutdown()


# --- the command ---------------------------------------------------------------------------------

def write_outputs(out: Path, actions: int, missing: dict, bending_stiffness: float, bending_rigidity: float = 0.0) -> str:
    rows = ResultsStore(out / "results.jsonl").read()
    physics = f" Simulator: MuJoCo bending springs of {bending_stiffness:g} N/m" + \
        (f", linear bending of {bending_rigidity:g} N m." if bending_rigidity else ".")
    table = table_markdown(rows, actions, missing, header="# medor-eval: normalized improvement (NI), mean ± std "
                                                          "over the episodes (the test states, each under its "
                                                          "sampler seeds); [the paper's Table 1]" + physics)
    table += "\n## Seconds (mean per episode and per decision)\n\n" + timing_markdown(rows)
    write_atomically(out / "table.md", table)
    for category in sorted({r["category"] for r in rows}):
        plot_ni(out / f"ni_{category.lower()}.png", rows, category, actions)
    return table


def main(argv: list[str] | None = None) -> int:
    from medor_dynamics.predictor import MODELS  # dynamics_node's models

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs") / "eval")
    parser.add_argument("--categories", nargs="+", default=["Trousers", "Shirt"])
    parser.add_argument("--tasks", nargs="+", default=["flattening", "canonicalization"],
                        choices=("flattening", "canonicalization"))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--states", type=int, default=10, help="test states per category and task")
    parser.add_argument("--sampler-seeds", type=positive_int, default=1, metavar="N",
                        help="episodes per state, planner_node seeded by the state's index + 1000 x r, r < N "
                             "(one state's NI moves with the seed alone; medor-compare averages a state's seeds)")
    parser.add_argument("--test-seed", type=int, default=TEST_SEED)
    parser.add_argument("--workers", type=int, default=1,
                        help="graphs run in parallel, and processes making the test states")
    parser.add_argument("--actions", type=int, default=3)
    parser.add_argument("--early-stop", action="store_true", help=f"stop an episode at NI >= {EARLY_STOP_NI}")
    parser.add_argument("--candidates", type=int, help="candidates per decision (default 500), for every category: "
                        "the planner's shipped per-category choice (planner.yaml's flattening_models) is dropped")
    parser.add_argument("--ceiling-candidates", type=int, default=20)
    parser.add_argument("--model", choices=MODELS,
                        help="dynamics_node's model (default xpbd) for every category, the shipped per-category "
                             "choice dropped; with mujoco use --candidates in the tens (one simulation each)")
    parser.add_argument("--category-model", action="append", default=[], metavar="CATEGORY=MODEL",
                        help="the model of one category, e.g. Shirt=mujoco (docs/planning.md: the measured choice)")
    parser.add_argument("--category-candidates", action="append", default=[], metavar="CATEGORY=N",
                        help="the candidates of one category, e.g. Shirt=40")
    parser.add_argument("--checkpoint", default="")
    parser.add_argument("--dynamics-param", action="append", default=[], metavar="NAME:=VALUE")
    parser.add_argument("--perception-param", action="append", default=[], metavar="NAME:=VALUE")
    parser.add_argument("--planner-param", action="append", default=[], metavar="NAME:=VALUE",
                        help="a planner_node parameter for every method, e.g. flattening_reward:=area")
    parser.add_argument("--resolution", type=float, default=0.018, help="sim-mesh edge length, m")
    parser.add_argument("--move-steps", type=int, default=50, help="primitive steps from pick to place")
    parser.add_argument("--settle-steps", type=int, default=30, help="primitive steps of settling")
    parser.add_argument("--bending-stiffness", type=float, default=EvalSettings.bending_stiffness,
                        help="sim_node's MuJoCo bending springs, N/m (0 = none, the physics before 2026-12-17); test "
                             "states are made with it, so another value needs another --out")
    parser.add_argument("--bending-rigidity", type=float, default=EvalSettings.bending_rigidity,
                        help="sim_node's MuJoCo linear bending, N m (0 = off; e.g. 5.3e-5, about denim's); the test "
                             "states are made with it, so another value needs another --out")
    parser.add_argument("--smoke", action="store_true",
                        help="one Shirt flattening state, one action, Random and Oracle, small settings (CI)")
    parser.add_argument("--worker-spec", type=Path, help=argparse.SUPPRESS)  # a worker process's episodes
    args = parser.parse_args(argv)
    shipped_models = args.model is None and args.candidates is None and not args.category_model \
        and not args.category_candidates
    args.model = args.model or EvalSettings.model
    args.candidates = args.candidates or EvalSettings.candidates
    if args.smoke:
        args.categories, args.tasks, args.methods, args.states, args.actions = ["Shirt"], ["flattening"], \
            ["random", "oracle"], 1, 1
        args.candidates, args.resolution, args.move_steps, args.settle_steps = 50, 0.03, 20, 10
        shipped_models = False
    settings = EvalSettings(actions=args.actions, candidates=args.candidates, ceiling_candidates=args.ceiling_candidates,
                            model=args.model, checkpoint=args.checkpoint, resolution=args.resolution,
                            category_models=parse_category_values(args.category_model, parser, "--category-model",
                                                                  str, MODELS),
                            category_candidates=parse_category_values(args.category_candidates, parser,
                                                                      "--category-candidates", positive_int),
                            shipped_models=shipped_models, early_stop=args.early_stop,
                            move_steps=args.move_steps, settle_steps=args.settle_steps,
                            bending_stiffness=args.bending_stiffness, bending_rigidity=args.bending_rigidity,
                            dynamics_params=parse_node_params(args.dynamics_param, parser, "--dynamics-param"),
                            perception_params=parse_node_params(args.perception_param, parser, "--perception-param"),
                            planner_params=parse_node_params(args.planner_param, parser, "--planner-param"))
    check_mujoco_candidates(settings, args.categories, parser)
    check_planner_params(settings, args.tasks, parser)
    fixed_seed = settings.planner_params.get("seed")  # one seed for every state (checked an int above)
    fixed_seed = None if fixed_seed is None else int(fixed_seed)
    try:
        sampler_seeds_of(0, args.sampler_seeds, fixed_seed)
    except ValueError as error:
        parser.error(f"--sampler-seeds {args.sampler_seeds} with --planner-param seed:={fixed_seed}: {error}")
    from rclpy.executors import ExternalShutdownException  # SIGTERM's end of a spin (SIGINT: KeyboardInterrupt)

    from medor_core.types import PlanningRefusedError

    if args.worker_spec is not None:
        spec = json.loads(args.worker_spec.read_text())
        try:
            run_worker(args.out, [Episode(**e) for e in spec["episodes"]], replace(settings, **spec["settings"]),
                       progress=False)
        except (KeyboardInterrupt, ExternalShutdownException):
            return 130  # the parent says so
        except PlanningRefusedError as error:
            print(refused_message(error), file=sys.stderr, flush=True)
            return 2
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    begin = time.monotonic()
    try:
        make_test_states(args.out, args.categories, args.tasks, args.states, args.test_seed, args.resolution,
                         args.bending_stiffness, args.workers, args.bending_rigidity)
    except ValueError as error:
        print(f"medor-eval: error: {error}", file=sys.stderr)
        return 2
    except RuntimeError as error:  # more state indices that yield no state than --states
        print(f"medor-eval: error: {error}; the states found are kept under {args.out / 'test_states'}: run again "
              "with fewer --states or another --test-seed", file=sys.stderr)
        return 2
    missing = missing_methods(args.methods, args.categories, args.tasks)
    for (category, task, method), why in sorted(missing.items()):
        print(f"medor-eval: {METHOD_LABELS[method]} on {category} {task}: missing ({why})", flush=True)
    done = ResultsStore(args.out / "results.jsonl").done()
    todo = [e for e in plan_episodes(args.methods, args.categories, args.tasks, args.states, args.sampler_seeds,
                                     fixed_seed)
            if e.key not in done and (e.category, e.task, e.method) not in missing]
    print(f"medor-eval: {len(todo)} episodes to run ({len(done)} done before) with {args.workers} worker(s)",
          flush=True)
    try:
        if args.workers <= 1:
            os.environ["ROS_DOMAIN_ID"] = str(claim_domain(preferred_domain()))  # the nodes inherit it
            print(f"medor-eval: ROS domain {os.environ['ROS_DOMAIN_ID']}", flush=True)
            run_worker(args.out, todo, settings)
        else:
            run_in_workers(args, todo, settings)
    except (KeyboardInterrupt, ExternalShutdownException):  # SIGINT, SIGTERM: the nodes were stopped on the way out
        print(f"medor-eval: interrupted; the finished episodes are in {args.out / 'results.jsonl'}, the same command "
              "resumes", file=sys.stderr, flush=True)
        return 130
    except PlanningRefusedError as error:
        print(refused_message(error), file=sys.stderr, flush=True)
        return 2
    table = write_outputs(args.out, args.actions, missing, args.bending_stiffness, args.bending_rigidity)
    print(table)
    print(f"medor-eval: {time.monotonic() - begin:.0f} s; results in {args.out}", flush=True)
    return 0


def refused_message(error: Exception) -> str:
    from medor_core.types import DecisionState

    if getattr(error, "state", None) == DecisionState.FAILED:
        return (f"medor-eval: error: {error}; dynamics_node's log (under /tmp/medor-eval-*/) says why its model "
                "fails; the finished episodes are kept, the same command resumes")
    return (f"medor-eval: error: {error}; give planner_node fewer candidates (--candidates, --category-candidates, "
            "--planner-param) or dynamics_node higher limits (--dynamics-param max_actions:=N, "
            "--dynamics-param max_vertex_rollouts:=N); the finished episodes are kept, the same command resumes")


def check_planner_params(settings: EvalSettings, tasks: list[str], parser) -> None:
    """Refuse, before any state is made or node started, a ``--planner-param`` planner_node would
    refuse (a wrong type, out of range, a bad table entry): its error names the parameter."""
    from medor_core.parameters import ParameterError

    for task in tasks:  # the values and the task's table do not depend on the category
        try:
            planner_config(task, settings.planner_params)
        except ParameterError as error:
            parser.error(f"--planner-param: {error}")


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise ValueError(text)
    return value


def preferred_domain() -> int:
    """Where the search for a free ROS domain starts: ``ROS_DOMAIN_ID`` when set, else by process id."""
    return int(os.environ.get("ROS_DOMAIN_ID") or 1 + os.getpid() % 100)


def run_in_workers(args, todo: list[Episode], settings: EvalSettings) -> None:
    """Split the episodes over ``--workers`` processes (``share_episodes``), each on its own ROS domain."""
    processes = []
    for w, share in enumerate(share_episodes(todo, args.workers)):
        spec = Path(tempfile.mkstemp(prefix="medor-eval-worker-", suffix=".json")[1])
        spec.write_text(json.dumps({"episodes": [vars(e) for e in share], "settings": asdict(settings)}))
        domain = claim_domain(preferred_domain() + w)  # held by this process until the workers end
        print(f"medor-eval: worker {w + 1} on ROS domain {domain}", flush=True)
        env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        processes.append(subprocess.Popen([sys.executable, "-m", "medor_bringup.eval", "--out", str(args.out),
                                           "--worker-spec", str(spec)], env=env))
    failed = [p.args for p in processes if p.wait() != 0]
    if failed:
        raise SystemExit(f"medor-eval: {len(failed)} worker(s) failed; rerun the same command to resume")


if __name__ == "__main__":
    sys.exit(main())
