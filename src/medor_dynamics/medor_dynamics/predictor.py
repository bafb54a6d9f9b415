"""The dynamics service's pure core: choose and load a model, answer rollout requests.

``make_model("xpbd")`` needs no weights; ``make_model("gnn", checkpoint)`` loads a checkpoint of
``medor-train-dynamics`` (weights_only) and fails at start-up with the file and field named when it
is missing or malformed; ``compile=True`` runs the GNN through torch.compile, which
``RolloutPredictor.warm_up`` then compiles before the first request.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from medor_core.types import InvalidDataError, RolloutRequest, RolloutResult
from medor_dynamics.gnn import load_checkpoint
from medor_dynamics.rollout import RolloutConfig, predict, warm_up
from medor_dynamics.xpbd import XpbdModel

MODELS = ("xpbd", "gnn")


def make_model(kind: str, checkpoint: str = "", device: str = "cpu", compile: bool = False):
    if kind == "xpbd":
        if compile:
            raise ValueError("compile: only model 'gnn' is compiled; use compile false with 'xpbd'")
        return XpbdModel()
    if kind == "gnn":
        if not checkpoint:
            raise ValueError("model 'gnn' needs the checkpoint parameter (a model.pt of medor-train-dynamics)")
        model = load_checkpoint(checkpoint, device)
        if compile:
            model.enable_compile()
        return model
    raise ValueError(f"model: {kind!r} is not one of {MODELS}")


@dataclass(frozen=True)
class PredictorLimits:
    max_actions: int = 2048
    max_vertices: int = 5000


class RolloutPredictor:
    def __init__(self, model, config: RolloutConfig = RolloutConfig(), limits: PredictorLimits = PredictorLimits()):
        self.model = model
        self.config = config
        self.limits = limits

    def __call__(self, request: RolloutRequest) -> RolloutResult:
        """Raises InvalidDataError for requests the model cannot take."""
        if request.mesh.num_faces == 0:
            raise InvalidDataError("mesh: has no faces, so no mesh edges")
        if request.num_actions > self.limits.max_actions:
            raise InvalidDataError(f"num_actions: {request.num_actions} exceeds max_actions {self.limits.max_actions}")
        if request.mesh.num_vertices > self.limits.max_vertices:
            raise InvalidDataError(f"mesh: {request.mesh.num_vertices} vertices exceed max_vertices "
                                   f"{self.limits.max_vertices}")
        with torch.no_grad():
            return predict(self.model, request, self.config)

    def warm_up(self) -> None:
        """Compile (a compiled GNN) or fill the caches now, on a small grid, not in the first request."""
        warm_up(self.model, self.config)
