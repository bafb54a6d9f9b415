"""dynamics_node: serves /medor/predict_rollouts (medor_msgs/srv/PredictRollouts).

The model is chosen by the ``model`` parameter: ``xpbd`` (physics, no weights, the default) or
``gnn`` with ``checkpoint`` (a model.pt of medor-train-dynamics; ``compile: true`` runs it through
torch.compile, compiled before the service starts). A malformed request (wrong array
sizes, non-finite values, K = 0, no faces) gets ``success: false`` and the reason; the node keeps
serving. A bad model or checkpoint fails at start-up with the file and field named.

Run: ``python -m medor_dynamics.dynamics_node --ros-args --params-file config/dynamics.yaml``
"""

from __future__ import annotations

import sys
import time

import rclpy
import torch
from medor_msgs.srv import PredictRollouts
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from medor_core import codecs
from medor_core.types import InvalidDataError
from medor_dynamics.predictor import PredictorLimits, RolloutPredictor, make_model
from medor_dynamics.rollout import RolloutConfig

_PARAMETERS = {
    "model": ("xpbd", "dynamics model: xpbd (no weights) or gnn"),
    "checkpoint": ("", "model.pt of medor-train-dynamics, for model gnn"),
    "device": ("cpu", "torch device: cpu or cuda"),
    "dtype": ("float32", "float32, bfloat16 or float64"),
    "chunk_size": (512, "candidates rolled out together"),
    "pull_steps": (10, "default model steps while pulling (reference code)"),
    "settle_steps": (6, "default model steps after the release (reference code)"),
    "max_actions": (2048, "larger requests are refused"),
    "torch_threads": (1, "torch CPU threads"),
    "compile": (False, "gnn only: run it through torch.compile (compiled at start-up: 11-35 s on 2 cores)"),
}


class DynamicsNode(Node):
    def __init__(self):
        super().__init__("dynamics_node")
        for name, (default, description) in _PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(description=description))
        value = lambda name: self.get_parameter(name).value  # noqa: E731
        torch.set_num_threads(value("torch_threads"))
        model = make_model(value("model"), value("checkpoint"), value("device"), value("compile"))
        config = RolloutConfig(pull_steps=value("pull_steps"), settle_steps=value("settle_steps"),
                               chunk_size=value("chunk_size"), device=value("device"), dtype=value("dtype"))
        self.predictor = RolloutPredictor(model, config, PredictorLimits(max_actions=value("max_actions")))
        if value("compile"):
            begin = time.perf_counter()
            self.predictor.warm_up()
            self.get_logger().info(f"compiled the {value('model')} model in {time.perf_counter() - begin:.1f} s")
        self.create_service(PredictRollouts, "/medor/predict_rollouts", self.on_request)
        self.get_logger().info(f"serving /medor/predict_rollouts with model {value('model')} on {value('device')}")

    def on_request(self, request, response):
        try:
            result = self.predictor(codecs.rollout_request_from_msg(request))
        except InvalidDataError as error:
            self.get_logger().warning(f"refused a PredictRollouts request: {error}")
            return codecs.rollout_error_to_response(str(error), response)
        except Exception as error:  # noqa: BLE001 - the service must answer and survive
            self.get_logger().error(f"PredictRollouts failed: {type(error).__name__}: {error}")
            return codecs.rollout_error_to_response(f"{type(error).__name__}: {error}", response)
        self.get_logger().info(f"predicted {result.final_positions.shape[0]} rollouts in {result.compute_time_s:.2f} s")
        return codecs.rollout_result_to_response(result, response)


def main(args=None) -> None:
    rclpy.init(args=args)
    node = None
    try:
        node = DynamicsNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as error:  # bad model, checkpoint or parameter: say why and stop
        print(f"dynamics_node: error: {error}", file=sys.stderr)
        sys.exit(2)
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
