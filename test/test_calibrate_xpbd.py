"""XPBD calibration on real collected data: the search never does worse than the defaults on what it
fits, its file round-trips into per-category models, and a bad file fails naming file and field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import yaml

from medor_core.canonical import lying_pose
from medor_core.types import ClothMesh, RolloutRequest
from medor_dynamics.calibrate import FITTED_FIELDS, draw_params, load_calibration, main
from medor_dynamics.predictor import (
    XPBD_CALIBRATION,
    CategoryModels,
    RolloutPredictor,
    make_model,
    resolve_xpbd_params_file,
)
from medor_dynamics.xpbd import XpbdModel, XpbdParams
from medor_sim_bridge.garments import downsample, make_garment
from test_train_dynamics import dataset, shirt_dataset  # noqa: F401 (fixtures: 3 Trousers, 2 Shirt trajectories)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def calibration(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("xpbd") / "xpbd_calibrated.yaml"
    assert main(["--data", str(dataset), "--out", str(out), "--trials", "4", "--train-actions", "3"]) == 0
    return out


def test_the_calibration_file_holds_the_best_trial_and_its_errors(calibration):
    document = yaml.safe_load(calibration.read_text())
    section = document["categories"]["Trousers"]
    assert set(section["params"]) == set(FITTED_FIELDS)
    assert section["train_error_mm"] <= section["defaults_train_error_mm"]  # trial 0 is the defaults
    assert 0 < section["held_out_error_mm"] and 0 < section["no_motion_held_out_mm"]
    assert section["held_out_actions"] == 2 and section["held_out_trajectories"] == 1
    best = XpbdParams(**{**dataclasses.asdict(XpbdParams()), **section["best_trial_params"]})
    if section["kept_defaults"]:  # the best trial did not beat the defaults by 5% on the held-out actions
        assert section["params"] == {name: getattr(XpbdParams(), name) for name in FITTED_FIELDS}
        assert section["held_out_error_mm"] > 0.95 * section["defaults_held_out_error_mm"] - 0.1
    else:
        assert section["params"] == {name: getattr(best, name) for name in FITTED_FIELDS}
        assert section["held_out_error_mm"] <= 0.95 * section["defaults_held_out_error_mm"] + 0.1


def test_an_update_adds_categories_of_another_directory_and_keeps_the_others(calibration, shirt_dataset, tmp_path):
    out = tmp_path / "both.yaml"
    out.write_text(calibration.read_text())
    assert main(["--data", str(shirt_dataset), "--out", str(out), "--trials", "2", "--train-actions", "1",
                 "--update"]) == 0
    document = yaml.safe_load(out.read_text())
    before = yaml.safe_load(calibration.read_text())["categories"]["Trousers"]
    assert document["categories"]["Trousers"]["params"] == before["params"]
    assert document["categories"]["Shirt"]["data"] == [str(shirt_dataset)]
    assert document["categories"]["Trousers"]["data"] == before["data"]
    assert set(load_calibration(out)) == {"Trousers", "Shirt"}


def test_a_larger_validation_fraction_holds_out_more_trajectories(dataset, tmp_path):
    out = tmp_path / "half.yaml"
    assert main(["--data", str(dataset), "--out", str(out), "--trials", "1", "--train-actions", "1",
                 "--validation-fraction", "0.5"]) == 0
    section = yaml.safe_load(out.read_text())["categories"]["Trousers"]
    assert section["held_out_trajectories"] == 2 and section["held_out_actions"] == 4  # 2 of the 3 trajectories
    with pytest.raises(SystemExit):
        main(["--data", str(dataset), "--out", str(out), "--validation-fraction", "1"])


def test_the_shipped_calibration_loads_and_names_its_categories():
    table = load_calibration(resolve_xpbd_params_file(XPBD_CALIBRATION))
    assert set(table) == {"Shirt", "Trousers", "Dress", "Skirt", "Jumpsuit"}


def test_the_denim_calibration_refits_trousers_only_and_keeps_the_shipped_others():
    """xpbd_calibrated_denim.yaml (make xpbd-calibration-denim): Trousers fitted to motion under
    denim-like linear bending, the other categories as the shipped file's."""
    shipped = load_calibration(resolve_xpbd_params_file(XPBD_CALIBRATION))
    denim = load_calibration(resolve_xpbd_params_file("xpbd_calibrated_denim.yaml"))
    assert set(denim) == set(shipped)
    assert all(denim[category] == shipped[category] for category in shipped if category != "Trousers")
    assert denim["Trousers"] != shipped["Trousers"]


def test_the_predictor_uses_a_category_s_fitted_parameters_and_the_defaults_for_others(calibration):
    fitted = load_calibration(calibration)["Trousers"]
    model = make_model("xpbd", xpbd_params_file=str(calibration))
    assert isinstance(model, CategoryModels) and model.for_category("Trousers").params == fitted
    assert model.for_category("Shirt").params == XpbdParams()
    planning = downsample(make_garment("Trousers", 0, 0.03))
    picks = lying_pose(planning.rest_positions)[[0, 5]]
    places = picks + [0.08, 0.0, 0.05]

    def predicted(category: str, predictor: RolloutPredictor) -> np.ndarray:
        mesh = ClothMesh(positions=lying_pose(planning.rest_positions), faces=planning.faces,
                         rest_positions=planning.rest_positions, category=category)
        request = RolloutRequest(mesh=mesh, picks=picks, places=places, pick_vertices=np.array([0, 5]))
        return predictor(request).final_positions

    calibrated, defaults = RolloutPredictor(model), RolloutPredictor(XpbdModel())
    np.testing.assert_allclose(predicted("Shirt", calibrated), predicted("Shirt", defaults))
    if fitted != XpbdParams():
        assert not np.allclose(predicted("Trousers", calibrated), predicted("Trousers", defaults))
    np.testing.assert_allclose(predicted("Trousers", calibrated),
                               predicted("Trousers", RolloutPredictor(XpbdModel(fitted))))


def test_a_bad_calibration_file_fails_naming_the_file_and_the_field(tmp_path, calibration):
    document = yaml.safe_load(calibration.read_text())
    document["categories"]["Trousers"]["params"]["friction"] = "high"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(document))
    with pytest.raises(ValueError, match=r"bad\.yaml.*categories\.Trousers\.params\.friction"):
        make_model("xpbd", xpbd_params_file=str(bad))
    document["categories"]["Trousers"]["params"] = {"stiffness": 1.0}
    bad.write_text(yaml.safe_dump(document))
    with pytest.raises(ValueError, match=r"categories\.Trousers\.params\.stiffness"):
        load_calibration(bad)
    with pytest.raises(ValueError, match="no_such.yaml"):
        make_model("xpbd", xpbd_params_file="no_such.yaml")
    assert dataclasses.asdict(load_calibration(calibration)["Trousers"]).keys() == dataclasses.asdict(XpbdParams()).keys()


def test_a_search_space_of_its_own_draws_within_its_ranges_and_keeps_the_other_fields():
    space = {"friction": (0.95, 1.0, "uniform"), "bend_compliance": (1e-5, 2e-5, "log"),
             "iterations": ((10,), None, "choice")}
    rng = np.random.default_rng(0)
    for _ in range(20):
        params = draw_params(rng, space)
        assert 0.95 <= params.friction <= 1.0 and 1e-5 <= params.bend_compliance <= 2e-5
        assert params.iterations == 10 and isinstance(params.iterations, int)
        assert (params.damping, params.relaxation) == (XpbdParams().damping, XpbdParams().relaxation)
