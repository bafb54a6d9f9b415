"""GNN dynamics: shapes, gradients, kinematic picking, checkpoints; batched rollouts with it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from medor_core.types import ClothMesh, RolloutRequest
from medor_dynamics.gnn import CONFIGS, GnnDynamics, InteractionBlock, edge_index, load_checkpoint, save_checkpoint
from medor_dynamics.graph import mesh_graph
from medor_dynamics.rollout import RolloutConfig, predict, rollout
from medor_sim_bridge.garments import downsample, make_garment

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def mesh() -> ClothMesh:
    planning = downsample(make_garment("Skirt", 0, 0.025))
    flat = planning.rest_positions * [1.0, 0.1, 1.0]  # squashed: some collision edges
    return ClothMesh(positions=flat, faces=planning.faces, rest_positions=planning.rest_positions)


def batch_inputs(model, mesh, k=3):
    graph = mesh_graph(mesh.faces, mesh.rest_positions)
    constants = model.prepare(graph, mesh.faces, mesh.rest_positions, k, torch.device("cpu"), torch.float32)
    history = torch.as_tensor(mesh.positions, dtype=torch.float32)[None, None].repeat(k, model.history_length + 1, 1, 1)
    history = history + torch.randn_like(history) * 0.001
    return graph, constants, history


def test_forward_gives_one_acceleration_per_node_and_gradients_flow(mesh):
    model = GnnDynamics(CONFIGS["tiny"])
    _, constants, history = batch_inputs(model, mesh)
    inputs = model.features(history, torch.tensor([0, 1, 2]), constants)
    assert inputs.nodes.shape == (3 * mesh.num_vertices, CONFIGS["tiny"].node_features)
    assert inputs.edges.shape[1] == 7 and (inputs.edges[:, 5:].sum(dim=1) == 1).all()
    assert (inputs.edges[:, 6] == 1).any(), "the squashed skirt has collision edges"
    output = model(inputs)
    assert output.shape == (3 * mesh.num_vertices, 3)
    output.square().mean().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters() if p.requires_grad)


def test_an_interaction_block_is_the_mlp_of_the_concatenated_edge_input():
    block = InteractionBlock(CONFIGS["tiny"])
    torch.manual_seed(0)
    nodes, edges = torch.randn(13, 16), torch.randn(30, 16)  # node 12 has no edges
    senders, receivers = torch.randint(0, 12, (30,)), torch.randint(0, 12, (30,))
    expected_edges = edges + block.edge_mlp(torch.cat([edges, nodes[senders], nodes[receivers]], dim=1))
    aggregated = torch.zeros_like(nodes).index_add_(0, receivers, expected_edges)
    expected_nodes = nodes + block.node_mlp(torch.cat([nodes, aggregated], dim=1))
    got_nodes, got_edges, latent = block(nodes, edges, edge_index(senders, receivers, 13))
    torch.testing.assert_close(got_edges, expected_edges)
    torch.testing.assert_close(got_nodes, expected_nodes)
    assert latent is None


def test_the_global_latent_joins_each_graph_s_nodes_and_only_its_own(mesh):
    """A pull at one node reaches every node of its graph within one forward pass with the global
    latent (2 message-passing steps reach only 2 hops without it), and never another graph."""
    torch.manual_seed(0)
    far_change = {}
    for name in ("tiny", "tiny-global"):
        model = GnnDynamics(CONFIGS[name]).eval()
        _, constants, history = batch_inputs(model, mesh, k=2)
        picked = torch.tensor([0, 0])
        base = model(model.features(history, picked, constants)).reshape(2, -1, 3)
        pulled = history.clone()
        pulled[0, -1, 0] += torch.tensor([0.05, 0.0, 0.02])  # candidate 0's picked node moves
        after = model(model.features(pulled, picked, constants)).reshape(2, -1, 3)
        far = (torch.as_tensor(mesh.positions) - torch.as_tensor(mesh.positions[0])).norm(dim=1) > 0.2
        assert torch.equal(after[1], base[1]), f"{name}: candidate 1 saw candidate 0's pull"
        far_change[name] = (after[0, far] - base[0, far]).abs().amax().item()
    assert far_change["tiny"] == 0.0 and far_change["tiny-global"] > 0.0


def test_rollout_steps_run_the_trained_network_in_float32_and_close_to_it_in_bfloat16(mesh):
    model = GnnDynamics(CONFIGS["tiny"]).eval()
    for parameter in model.parameters():  # weights large enough for the dtype to show
        torch.nn.init.normal_(parameter, std=0.3)
    graph, constants, history = batch_inputs(model, mesh)
    picked, picker = torch.tensor([0, 5, 9]), history[:, -1, [0, 5, 9]].diagonal().T + 0.01
    with torch.no_grad():
        inputs = model.features(model.seen_history(history, picked, picker), picked, constants)
        expected = model.output_normalizer.inverse(model(inputs))
        full = model.step(history, picked, picker, constants)
        half = model.step(history, picked, picker, {**constants, "dtype": torch.bfloat16})
    velocity = (history[:, -1] - history[:, -2]) / model.dt + expected.reshape(full.shape) * model.dt
    free = torch.ones(full.shape[:2], dtype=torch.bool)
    free[torch.arange(3), picked] = False
    torch.testing.assert_close(full[free], (history[:, -1] + velocity * model.dt)[free])
    step = (full - history[:, -1]).norm(dim=-1)[free]
    assert ((half - full).norm(dim=-1)[free] < 0.05 * step.mean() + 1e-5).float().mean() > 0.95
    assert len(model._inference_cache) == 1  # the bfloat16 copy; float32 used the model itself


def test_the_bfloat16_copy_follows_weight_updates(mesh):
    model = GnnDynamics(CONFIGS["tiny"]).eval()
    bf16 = model.inference_network(torch.bfloat16)
    assert model.inference_network(torch.bfloat16) is bf16
    with torch.no_grad():
        model.decoder[-1].bias.add_(1.0)  # as an optimiser step does
    assert model.inference_network(torch.bfloat16) is not bf16


def test_edges_never_join_two_candidates(mesh):
    model = GnnDynamics(CONFIGS["tiny"])
    _, constants, history = batch_inputs(model, mesh, k=4)
    inputs = model.features(history, None, constants)
    n = mesh.num_vertices
    assert torch.equal(inputs.senders // n, inputs.receivers // n)


def test_the_integrator_and_its_inverse_agree(mesh):
    model = GnnDynamics(CONFIGS["tiny"])
    _, _, history = batch_inputs(model, mesh)
    later = history[:, -1] + torch.randn_like(history[:, -1]) * 0.01
    torch.testing.assert_close(model.integrate(history, model.acceleration_of(history, later)), later)
    still = history[:, -1:].repeat(1, history.shape[1], 1, 1)
    torch.testing.assert_close(model.integrate(still, torch.zeros_like(still[:, 0])), still[:, -1])


def test_the_picked_flag_marks_only_the_candidates_that_still_hold_the_cloth(mesh):
    model = GnnDynamics(CONFIGS["tiny"])
    _, constants, history = batch_inputs(model, mesh, k=3)
    n = mesh.num_vertices
    picked = torch.tensor([4, 9, 2])
    inputs = model.features(history, picked, constants, holding=torch.tensor([True, False, True]))
    flags = inputs.nodes[:, -2].reshape(3, n)
    assert flags.sum() == 2 and flags[0, 4] == 1 and flags[1].sum() == 0 and flags[2, 2] == 1
    torch.testing.assert_close(inputs.nodes[:, -1], 1.0 - inputs.nodes[:, -2])
    everyone = model.features(history, picked, constants)
    assert everyone.nodes[:, -2].sum() == 3


def test_the_network_sees_the_picked_node_at_this_step_s_picker_position(mesh):
    model = GnnDynamics(CONFIGS["tiny"])
    _, _, history = batch_inputs(model, mesh, k=2)
    picker = torch.tensor([[0.1, 0.0, 0.05], [0.0, 0.1, 0.02]])
    seen = model.seen_history(history, torch.tensor([4, 9]), picker, holding=torch.tensor([True, False]))
    torch.testing.assert_close(seen[0, -1, 4], picker[0])
    assert torch.equal(seen[1], history[1]) and torch.equal(seen[:, :-1], history[:, :-1])
    legacy = GnnDynamics(dataclasses.replace(CONFIGS["tiny"], picker_moves_first=False))
    assert legacy.seen_history(history, torch.tensor([4, 9]), picker) is history


def test_the_picked_node_follows_the_picker(mesh):
    model = GnnDynamics(CONFIGS["tiny"])
    _, constants, history = batch_inputs(model, mesh, k=2)
    picker = torch.tensor([[0.1, 0.0, 0.05], [0.0, 0.1, 0.02]])
    with torch.no_grad():
        new = model.step(history, torch.tensor([4, 9]), picker, constants)
    assert new.shape == history[:, -1].shape
    torch.testing.assert_close(new[0, 4], picker[0])
    torch.testing.assert_close(new[1, 9], picker[1])


def test_full_config_is_the_papers():
    config = CONFIGS["full"]
    assert (config.hidden, config.mlp_layers, config.message_passing_steps, config.history) == (128, 3, 10, 5)
    assert config.collision_radius == pytest.approx(0.036) and config.dt == pytest.approx(0.05)


@pytest.mark.parametrize("name", ["tiny", "tiny-global"])
def test_checkpoint_round_trip_keeps_the_config(tmp_path, mesh, name):
    model = GnnDynamics(CONFIGS[name])
    save_checkpoint(tmp_path / "m.pt", model)
    loaded = load_checkpoint(tmp_path / "m.pt")
    assert loaded.config == CONFIGS[name]
    _, constants, history = batch_inputs(model, mesh)
    inputs = model.features(history, torch.tensor([0, 1, 2]), constants)
    torch.testing.assert_close(loaded(inputs), model.eval()(inputs))


def test_checkpoint_round_trip_with_weights_only(tmp_path, mesh):
    model = GnnDynamics(CONFIGS["tiny"])
    model.output_normalizer.std.fill_(2.5)
    save_checkpoint(tmp_path / "model.pt", model, {"epoch": 3})
    loaded = load_checkpoint(tmp_path / "model.pt")
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    assert loaded.config == model.config


def test_a_broken_checkpoint_names_the_file_and_field(tmp_path):
    path = tmp_path / "bad.pt"
    torch.save({"config": {"hidden": 16}}, path)
    with pytest.raises(ValueError, match=r"bad.pt: checkpoint has no 'state_dict' field"):
        load_checkpoint(path)
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pt: cannot load"):
        load_checkpoint(tmp_path / "garbage.pt")


def test_rollout_returns_one_final_mesh_per_candidate_in_chunks(mesh):
    model = GnnDynamics(CONFIGS["tiny"]).eval()
    rng = np.random.default_rng(0)
    picks = mesh.positions[rng.integers(0, mesh.num_vertices, 5)]
    places = picks + [0.05, 0.0, 0.03]
    whole = rollout(model, mesh, picks, places, config=RolloutConfig(pull_steps=3, settle_steps=2))
    chunked = rollout(model, mesh, picks, places, config=RolloutConfig(pull_steps=3, settle_steps=2, chunk_size=2))
    assert whole.shape == (5, mesh.num_vertices, 3) and np.isfinite(whole).all()
    np.testing.assert_allclose(whole, chunked, atol=1e-5)


def test_predict_serves_a_request_with_default_steps(mesh):
    model = GnnDynamics(CONFIGS["tiny"]).eval()
    request = RolloutRequest(mesh=mesh, picks=mesh.positions[:2], places=mesh.positions[:2] + 0.02,
                             pick_vertices=np.array([0, 1]), num_pull_steps=2, num_settle_steps=1)
    result = predict(model, request)
    assert result.final_positions.shape == (2, mesh.num_vertices, 3) and result.compute_time_s > 0


def test_the_shipped_cpu_model_loads_and_predicts(mesh):
    from conftest import REPO_ROOT

    model = load_checkpoint(REPO_ROOT / "models" / "gnn_cpu.pt")
    assert model.config == CONFIGS["cpu-global"]  # models/gnn_cpu.md
    final = rollout(model, mesh, mesh.positions[:2], mesh.positions[:2] + 0.03,
                    config=RolloutConfig(pull_steps=2, settle_steps=1))
    assert final.shape == (2, mesh.num_vertices, 3) and np.isfinite(final).all()


def test_a_compiled_model_warms_up_on_both_graph_sizes_and_matches_eager(mesh):
    from torch._dynamo.utils import counters

    from medor_dynamics.rollout import warm_up

    eager = GnnDynamics(CONFIGS["tiny"]).eval()
    compiled = GnnDynamics(CONFIGS["tiny"]).eval()
    compiled.load_state_dict(eager.state_dict())
    compiled.enable_compile()
    before = counters["stats"]["unique_graphs"]
    warm_up(compiled)
    graphs = counters["stats"]["unique_graphs"]
    assert graphs - before == 2, "the warm-up compiles the graphs of fewer and more than 32766 edges"
    rng = np.random.default_rng(1)
    for k in (1, 7):
        picks = mesh.positions[rng.integers(0, mesh.num_vertices, k)]
        config = RolloutConfig(pull_steps=2, settle_steps=1)
        np.testing.assert_allclose(rollout(compiled, mesh, picks, picks + 0.03, config=config),
                                   rollout(eager, mesh, picks, picks + 0.03, config=config), atol=1e-5)
    assert counters["stats"]["unique_graphs"] == graphs, "no compiling after the warm-up"


def test_make_model_compiles_the_gnn_only_when_asked():
    from conftest import REPO_ROOT

    from medor_dynamics.predictor import make_model

    checkpoint = str(REPO_ROOT / "models" / "gnn_cpu.pt")
    assert make_model("gnn", checkpoint, compile=True).compile_inference
    assert not make_model("gnn", checkpoint).compile_inference
