"""dynamics_node: serves /medor/predict_rollouts (medor_msgs/srv/PredictRollouts).

The model is chosen by the ``model`` parameter: ``xpbd`` (physics, no weights, the default),
``mujoco`` (the simulator's cloth physics on the planning mesh, one simulated pick-and-place per
candidate: for tens of candidates, ``mujoco_max_candidates``; it ranks the candidates of stiff
crumpled garments where XPBD and the GNN do not, docs/planning.md) or ``gnn`` with ``checkpoint`` (a
model.pt of medor-train-dynamics; ``compile: true`` runs it through torch.compile, compiled before
the service starts). ``extra_models`` (e.g. ``mujoco``) are loaded too and answer the requests that
name one (PredictRollouts' ``model``; planner_node's ``flattening_models`` asks for them per garment
category); a request naming a model not served is refused. The ``mujoco`` model's cloth bends as
``mujoco_bending_stiffness`` and ``mujoco_bending_rigidity`` say, set as sim_node's
``bending_stiffness`` and ``bending_rigidity`` (medor-eval and medor-graph pass sim_node's own); a mesh
beyond linear bending's stable range is refused as malformed. Requests are rolled out one at a time by
the node's worker thread, never in the service callback, which only hands the request over and
awaits the answer. A request beyond the limits (``max_actions``, ``max_vertices``,
``max_vertex_rollouts`` = K x N, ``max_steps``) or malformed (wrong array sizes, non-finite values,
K = 0, no faces) gets ``success: false`` and the reason at once, with ``error_code``
``ERROR_REFUSED`` (beyond the limits or the models served: asking again gets the same answer) or
``ERROR_MALFORMED``; the node keeps serving. A bad
model, parameter or checkpoint fails at start-up naming the file and field. Once the model is ready
the node publishes its heartbeat /medor/predict_rollouts/alive.

Run: ``python -m medor_dynamics.dynamics_node --ros-args --params-file <share>/medor_dynamics/config/dynamics.yaml``
"""

from __future__ import annotations

import sys
import time

import torch
from medor_msgs.srv import PredictRollouts
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node

from medor_core import codecs
from medor_core.cloth_physics import MujocoParams
from medor_core.heartbeat import start_heartbeat
from medor_core.node_main import run_node
from medor_core.parameters import ParameterError, ParameterSpec, declare_parameters, refuse_unappliable_changes
from medor_core.topics import DYNAMICS_HEARTBEAT_TOPIC, PREDICT_ROLLOUTS_SERVICE
from medor_core.types import InvalidDataError, RequestRefusedError
from medor_core.worker import Worker, await_job
from medor_dynamics.predictor import (
    MODELS,
    XPBD_CALIBRATION,
    PredictorLimits,
    RolloutPredictor,
    make_model,
    parse_model_names,
)
from medor_dynamics.physics_model import PhysicsModelConfig, model_params
from medor_dynamics.rollout import DEFAULT_PULL_STEPS, DEFAULT_SETTLE_STEPS, RolloutConfig

_LIMITS = PredictorLimits()
PARAMETERS = [
    ParameterSpec("model", "xpbd", "dynamics model: xpbd (no weights), mujoco (simulated candidates, no weights) "
                  "or gnn", choices=MODELS),
    ParameterSpec("extra_models", "", "further models served to requests that name one (PredictRollouts' model; "
                  "the planner's flattening_models), comma-separated, e.g. mujoco; \"\": only model"),
    ParameterSpec("checkpoint", "", "model.pt of medor-train-dynamics, for model gnn"),
    ParameterSpec("xpbd_params_file", XPBD_CALIBRATION, "model xpbd: per-category parameters of "
                  "medor-calibrate-xpbd (a path, or a file name of share/medor_dynamics/config); empty: the defaults"),
    ParameterSpec("mujoco_max_candidates", PhysicsModelConfig.max_candidates, "model mujoco: larger requests are refused (one simulated "
                  "pick-and-place, 0.3-1 s, per candidate)", low=1, high=4096),
    ParameterSpec("mujoco_workers", 1, "model mujoco: threads simulating candidates side by side, one core "
                  "each (the result does not depend on it)", low=1, high=256),
    ParameterSpec("mujoco_bending_stiffness", MujocoParams.bending_stiffness, "model mujoco: its bending springs, "
                  "N/m (set as sim_node's bending_stiffness; 0 = none)", low=0.0, high=30.0),
    ParameterSpec("mujoco_bending_rigidity", MujocoParams.bending_rigidity, "model mujoco: its linear bending, N m "
                  "(set as sim_node's bending_rigidity; 0 = off; a mesh beyond its stable range is refused)",
                  low=0.0, high=1e-3),
    ParameterSpec("device", "cpu", "torch device", choices=("cpu", "cuda")),
    ParameterSpec("dtype", "float32", "rollout dtype", choices=("float32", "bfloat16", "float64")),
    ParameterSpec("chunk_size", 512, "candidates rolled out together", low=1, high=4096),
    ParameterSpec("pull_steps", DEFAULT_PULL_STEPS, "default model steps while pulling (reference code)",
                  low=1, high=_LIMITS.max_steps),
    ParameterSpec("settle_steps", DEFAULT_SETTLE_STEPS, "default model steps after the release (reference code)",
                  low=0, high=_LIMITS.max_steps),
    ParameterSpec("max_actions", _LIMITS.max_actions, "larger requests are refused", low=1, high=65536),
    ParameterSpec("max_vertices", _LIMITS.max_vertices, "meshes with more vertices are refused", low=3, high=100_000),
    ParameterSpec("max_vertex_rollouts", _LIMITS.max_vertex_rollouts,
                  "requests with more actions x vertices are refused", low=1, high=10**9),
    ParameterSpec("max_steps", _LIMITS.max_steps, "requests with more pull or settle steps are refused",
                  low=1, high=1000),
    ParameterSpec("max_abs_coordinate", _LIMITS.max_abs_coordinate,
                  "requests with geometry further from the origin are refused, m", low=0.1, high=1000.0),
    ParameterSpec("torch_threads", 1, "torch CPU threads", low=1, high=256),
    ParameterSpec("compile", False, "gnn only: run it through torch.compile (compiled at start-up: 11-35 s on 2 cores)"),
]


class DynamicsNode(Node):
    def __init__(self, argv: list[str] | None = None):
        super().__init__("dynamics_node")
        values = declare_parameters(self, PARAMETERS, argv)
        refuse_unappliable_changes(self, PARAMETERS)
        torch.set_num_threads(values["torch_threads"])
        try:
            extra_models = parse_model_names(values["extra_models"])
        except ValueError as error:
            raise ParameterError(f"parameter {error}") from None
        if values["compile"] and "gnn" not in (values["model"], *extra_models):
            raise ParameterError(f"parameter compile: only model 'gnn' is compiled; use compile false with "
                                 f"{values['model']!r}")
        physics = PhysicsModelConfig(params=model_params(values["mujoco_bending_stiffness"], values["mujoco_bending_rigidity"]),
                                     max_candidates=values["mujoco_max_candidates"], workers=values["mujoco_workers"])
        load = lambda name: make_model(name, values["checkpoint"], values["device"],  # noqa: E731
                                       values["compile"] and name == "gnn", values["xpbd_params_file"], physics)
        config = RolloutConfig(pull_steps=values["pull_steps"], settle_steps=values["settle_steps"],
                               chunk_size=values["chunk_size"], device=values["device"], dtype=values["dtype"])
        limits = PredictorLimits(max_actions=values["max_actions"], max_vertices=values["max_vertices"],
                                 max_vertex_rollouts=values["max_vertex_rollouts"], max_steps=values["max_steps"],
                                 max_abs_coordinate=values["max_abs_coordinate"])
        self.predictor = RolloutPredictor.serving((values["model"], *extra_models), load, config, limits)
        served = ", ".join(self.predictor.served)
        self.worker = Worker("dynamics_node worker")
        if values["compile"]:
            begin = time.perf_counter()
            self.predictor.warm_up()
            self.get_logger().info(f"compiled the {values['model']} model in {time.perf_counter() - begin:.1f} s")
        self.create_service(PredictRollouts, PREDICT_ROLLOUTS_SERVICE, self.on_request,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.heartbeat = start_heartbeat(self, DYNAMICS_HEARTBEAT_TOPIC, f"dynamics_node ({served})")
        self.get_logger().info(f"serving {PREDICT_ROLLOUTS_SERVICE} with model {values['model']}"
                               + (f" (and {', '.join(extra_models)} on request)" if extra_models else "")
                               + f" on {values['device']}"
                               + (f"; mujoco's cloth: bending springs {physics.params.bending_stiffness:g} N/m, linear "
                                  f"bending {physics.params.bending_rigidity:g} N m"
                                  if "mujoco" in (values["model"], *extra_models) else ""))

    async def on_request(self, request, response):
        try:
            rollout_request = codecs.rollout_request_from_msg(request)
            self.predictor.check(rollout_request)
        except InvalidDataError as error:
            self.get_logger().warning(f"refused a PredictRollouts request: {error}")
            code = response.ERROR_REFUSED if isinstance(error, RequestRefusedError) else response.ERROR_MALFORMED
            return codecs.rollout_error_to_response(str(error), response, code)
        try:
            result = await await_job(self.executor, self.worker, self.predictor, rollout_request,
                                     self.worker.stopping.is_set)
        except Exception as error:  # noqa: BLE001 - the service must answer and survive
            self.get_logger().error(f"PredictRollouts failed: {type(error).__name__}: {error}")
            return codecs.rollout_error_to_response(f"{type(error).__name__}: {error}", response)
        if result is None or self.worker.stopping.is_set():  # cancelled, or a mujoco request cut short
            return codecs.rollout_error_to_response("dynamics_node is shutting down", response)
        self.get_logger().info(f"predicted {result.final_positions.shape[0]} rollouts with "
                               f"{rollout_request.model or self.predictor.name} in {result.compute_time_s:.2f} s")
        return codecs.rollout_result_to_response(result, response)

    def destroy_node(self):
        self.worker.stop()  # joined: no request runs after it
        self.predictor.close()
        return super().destroy_node()


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(DynamicsNode, "dynamics_node", args))


if __name__ == "__main__":
    main()
