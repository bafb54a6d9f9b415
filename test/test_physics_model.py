"""The mujoco dynamics model: the simulator's cloth physics on the planning mesh, candidate by candidate."""

from __future__ import annotations

import numpy as np
import pytest

from medor_core.cloth_physics import MujocoParams
from medor_core.topology import edge_lengths, unique_edges
from medor_core.types import ClothMesh, InvalidDataError, RolloutRequest
from medor_dynamics.physics_model import MODEL_TIMESTEP_S, ClothBody, MujocoDynamics, PhysicsModelConfig, model_params
from medor_dynamics.predictor import RolloutPredictor, make_model
from test_xpbd import flat_sheet


@pytest.fixture(scope="module")
def model():
    dynamics = MujocoDynamics()
    yield dynamics
    dynamics.close()


def test_layers_come_from_the_sign_of_the_rest_pose_y():
    rest = np.array([[0, 0.02, 0], [0, -0.03, 0], [0, 0.0004, 0.1], [0.1, 0.0, 0.1]], np.float32)
    mesh = ClothMesh(positions=rest, faces=np.array([[0, 2, 3], [1, 3, 2]]), rest_positions=rest)
    np.testing.assert_array_equal(ClothBody.from_mesh(mesh).layer, [1, -1, 0, 0])


def test_a_no_op_is_unchanged_a_pull_moves_the_corner_and_a_miss_changes_nothing(model):
    sheet = flat_sheet(6, 0.1)
    corner = sheet.positions[0].astype(np.float64)
    off_cloth = corner + [-0.3, 0.0, 0.0]  # 30 cm beside the sheet: nothing to grab
    picks = np.stack([corner, corner, off_cloth])
    places = np.stack([corner, corner + [-0.05, 0.0, 0.03], off_cloth + [0.05, 0.0, 0.0]])
    final = model.predict_request(RolloutRequest(mesh=sheet, picks=picks, places=places)).final_positions
    assert final.shape == (3, 36, 3)
    np.testing.assert_array_equal(final[0], sheet.positions)
    np.testing.assert_array_equal(final[2], sheet.positions)
    assert final[1, 0, 0] < corner[0] - 0.03, "the pulled corner did not follow the picker"
    edges = unique_edges(sheet.faces)
    stretch = edge_lengths(final[1], edges) / edge_lengths(sheet.positions, edges)
    assert stretch.max() < 1.3, "the cloth tore rather than followed"
    assert model.last_counts.simulated == 1 and model.last_counts.noop == 1 and model.last_counts.missed == 1


def test_a_vertex_in_no_face_stays_put_and_the_others_are_simulated_as_without_it(model):
    """Perception's planning meshes have a few vertices in no face; MuJoCo's mesh loader drops them."""
    sheet = flat_sheet(6, 0.1)
    corner = sheet.positions[0].astype(np.float64)
    picks, places = np.stack([corner, corner]), np.stack([corner + [-0.05, 0.0, 0.03], corner + [0.0, -0.04, 0.02]])
    alone = np.array([[0.0, 0.0, 0.0]], np.float32)  # mesh vertex 0, in no face
    mesh = ClothMesh(positions=np.vstack([alone, sheet.positions]), faces=sheet.faces + 1)
    body = ClothBody.from_mesh(mesh)
    np.testing.assert_array_equal(body.vertices, np.arange(1, 37))
    final = model.predict_request(RolloutRequest(mesh=mesh, picks=picks, places=places)).final_positions
    without = model.predict_request(RolloutRequest(mesh=sheet, picks=picks, places=places)).final_positions
    assert model.last_counts.simulated == 2
    np.testing.assert_array_equal(final[:, 0], np.repeat(alone, 2, 0))
    np.testing.assert_array_equal(final[:, 1:], without)


def test_an_edge_squeezed_at_the_start_is_no_divergence_when_it_opens_to_its_rest_length(model):
    """A reconstructed start squeezes some edges to a millimetre; opening one is not a divergence."""
    sheet = flat_sheet(6, 0.1)
    squeezed = sheet.positions.astype(np.float64).copy()
    squeezed[7] = squeezed[8] + [-0.001, 0.0, 0.0]  # edges 7-8 (rest 2 cm) squeezed to 1 mm
    model.load(ClothBody.from_mesh(ClothMesh(positions=squeezed.astype(np.float32), faces=sheet.faces,
                                             rest_positions=sheet.positions)), squeezed)
    stretch = model.world.edge_stretch(sheet.positions.astype(np.float64))  # every edge at its rest length
    assert stretch.max() == pytest.approx(1.0)  # against the start's 1 mm the opened edge 7-8 is 20 x
    model.world.check_divergence(sheet.positions.astype(np.float64))


def test_a_start_with_compressed_edges_stays_at_rest_only_with_start_edge_rest():
    sheet = flat_sheet(6, 0.1)
    squeezed = sheet.positions * np.array([0.9, 0.9, 1.0], np.float32)  # every edge 10 % short of its rest length
    mesh = ClothMesh(positions=squeezed, faces=sheet.faces, rest_positions=sheet.positions)
    drift = {}
    no_bending = MujocoParams(timestep=MODEL_TIMESTEP_S, bending_stiffness=0.0)  # the squeeze shortens the springs too
    for edge_rest in ("start", "rest"):
        dynamics = MujocoDynamics(PhysicsModelConfig(params=no_bending, edge_rest=edge_rest))
        dynamics.load(ClothBody.from_mesh(mesh), squeezed.astype(np.float64))
        dynamics.world.settle(0.3)
        # horizontal: both settle ~1 mm onto the table (contact margin), only "rest" spreads out
        drift[edge_rest] = np.linalg.norm(dynamics.world.positions()[:, :2] - squeezed[:, :2], axis=1).mean()
        dynamics.close()
    assert drift["start"] < 0.0005 and drift["rest"] > 0.003, drift


def test_the_predictor_serves_it_and_refuses_more_than_max_candidates_or_stops_early():
    predictor = RolloutPredictor(make_model("mujoco", physics=PhysicsModelConfig(max_candidates=2)))
    sheet = flat_sheet(5, 0.08)
    corner = sheet.positions[0]
    request = RolloutRequest(mesh=sheet, picks=np.stack([corner, corner]), places=np.stack([corner, corner + 0.02]))
    assert predictor(request).final_positions.shape == (2, 25, 3)
    with pytest.raises(InvalidDataError, match="max_candidates 2"):
        predictor.check(RolloutRequest(mesh=sheet, picks=np.zeros((3, 3)), places=np.ones((3, 3))))
    stopped = predictor(request, should_stop=lambda: True)
    np.testing.assert_array_equal(stopped.final_positions, np.repeat(sheet.positions[None], 2, 0))
    with pytest.raises(ValueError, match="compile"):
        make_model("mujoco", compile=True)


def test_a_predictor_serving_two_models_answers_each_request_with_the_one_it_names():
    from medor_dynamics.predictor import parse_model_names
    from medor_dynamics.xpbd import XpbdModel

    xpbd, mujoco = XpbdModel(), make_model("mujoco", physics=PhysicsModelConfig(max_candidates=2))
    predictor = RolloutPredictor(xpbd, name="xpbd", others={"mujoco": mujoco})
    assert predictor.served == ("xpbd", "mujoco")
    sheet = flat_sheet(5, 0.08)
    corner = sheet.positions[0]
    request = RolloutRequest(mesh=sheet, picks=np.stack([corner] * 3), places=np.stack([corner + 0.02] * 3))
    assert predictor.model_for(request) is xpbd and predictor(request).final_positions.shape == (3, 25, 3)
    named = dict(mesh=sheet, picks=request.picks, places=request.places)
    assert predictor.model_for(RolloutRequest(**named, model="xpbd")) is xpbd
    with pytest.raises(InvalidDataError, match="max_candidates 2"):  # the mujoco model's own limit
        predictor.check(RolloutRequest(**named, model="mujoco"))
    two = RolloutRequest(mesh=sheet, picks=request.picks[:2], places=request.places[:2], model="mujoco")
    assert predictor.model_for(two) is mujoco and predictor(two).final_positions.shape == (2, 25, 3)
    with pytest.raises(InvalidDataError, match="'gnn' is not served here \\(serving xpbd, mujoco\\): add it to "
                                               "dynamics_node's extra_models"):
        predictor(RolloutRequest(**named, model="gnn"))
    loaded = []
    served = RolloutPredictor.serving(("xpbd", "mujoco", "xpbd"), lambda name: loaded.append(name) or name)
    assert served.served == ("xpbd", "mujoco") and loaded == ["xpbd", "mujoco"]  # each loaded once, default first
    assert parse_model_names(" mujoco, gnn ") == ("mujoco", "gnn") and parse_model_names("") == ()
    for text, says in [("physx", "'physx' is not one of"), ("mujoco,mujoco", "names a model twice")]:
        with pytest.raises(ValueError, match="extra_models") as error:
            parse_model_names(text)
        assert says in str(error.value)
    predictor.close()


def test_workers_simulate_the_same_candidates_as_one_and_stop_early(model):
    sheet = flat_sheet(6, 0.1)
    corners = sheet.positions[[0, 5, 30, 35]].astype(np.float64)
    directions = np.array([[-1.0, -1.0, 0.5], [1.0, -1.0, 0.5], [-1.0, 1.0, 0.5], [1.0, 1.0, 0.5]])
    picks = np.concatenate([corners, corners[:1], corners[:1] + [-0.3, 0.0, 0.0]])  # + a no-op and a miss
    places = np.concatenate([corners + 0.04 * directions, corners[:1], corners[:1] + [-0.25, 0.0, 0.0]])
    request = RolloutRequest(mesh=sheet, picks=picks, places=places)
    alone = model.predict_request(request).final_positions
    threaded = MujocoDynamics(PhysicsModelConfig(workers=2))
    try:
        np.testing.assert_array_equal(threaded.predict_request(request).final_positions, alone)
        assert (threaded.last_counts.simulated, threaded.last_counts.noop, threaded.last_counts.missed) == (4, 1, 1)
        stopped = threaded.predict_request(request, should_stop=lambda: True)
        np.testing.assert_array_equal(stopped.final_positions, np.repeat(sheet.positions[None], 6, 0))
        assert threaded.last_counts.simulated == 0
    finally:
        threaded.close()
    with pytest.raises(ValueError, match="workers"):
        PhysicsModelConfig(workers=0)


def test_the_model_runs_the_linear_bending_it_is_given_and_refuses_a_mesh_beyond_its_stable_range():
    """dynamics_node's ``mujoco_bending_rigidity`` (set as sim_node's ``bending_rigidity``): the same
    pull under a denim-like rigidity ends elsewhere than under none, sane; one beyond the explicit
    step's stable range on the request's mesh is refused, naming the parameter, before any candidate."""
    sheet = flat_sheet(6, 0.1)
    corner = sheet.positions[0].astype(np.float64)
    request = RolloutRequest(mesh=sheet, picks=corner[None], places=(corner + [0.0, -0.06, 0.04])[None])
    finals = {}
    for rigidity in (0.0, 5e-5):
        dynamics = MujocoDynamics(PhysicsModelConfig(params=model_params(0.0, rigidity)))
        assert dynamics.world.params.bending_rigidity == rigidity and dynamics.world.params.timestep == MODEL_TIMESTEP_S
        finals[rigidity] = dynamics.predict_request(request).final_positions[0]
        assert dynamics.last_counts.simulated == 1
        dynamics.close()
    edges = unique_edges(sheet.faces)
    assert (edge_lengths(finals[5e-5], edges) / edge_lengths(sheet.positions, edges)).max() < 1.3
    assert np.abs(finals[5e-5] - finals[0.0]).max() > 1e-3, "the linear bending changed nothing"
    stiff = MujocoDynamics(PhysicsModelConfig(params=model_params(0.0, 1e-3)))
    with pytest.raises(InvalidDataError, match="bending_rigidity: 0.001 N m is beyond the explicit step's stable range"):
        stiff.predict_request(request)
    stiff.close()


def test_a_planning_mesh_whose_vertices_once_shared_a_sim_vertex_loads(model):
    """Jumpsuit 8 700 003's planning mesh had two pairs of vertices at one position each, which
    MuJoCo's loader merged ("repeated vertex in element"); registered distinctly, it loads."""
    from medor_sim_bridge.garments import downsample, make_garment

    planning = downsample(make_garment("Jumpsuit", 8_700_003))
    rest = planning.rest_positions.astype(np.float32)
    model.load(ClothBody.from_mesh(ClothMesh(positions=rest, faces=planning.faces, rest_positions=rest)),
               rest.astype(np.float64))
    assert model.world.positions().shape == (planning.num_vertices, 3)
