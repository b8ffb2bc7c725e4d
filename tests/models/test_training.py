"""bucketfill train and the controller bundle set it writes."""

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from bucketfill.cli import main as cli_main
from bucketfill.core.errors import BundleError, InputError
from bucketfill.core.trials import TrialDataset
from bucketfill.models.bundle import seal_manifest
from bucketfill.models.bundleset import ControllerBundle, find_bundle_sets
from bucketfill.models.training import TrainConfig, train, train_bundle_set
from bucketfill.sim.collector import collect

CONFIG = TrainConfig(fill_points=40, soil_points=80, holdout=0.25, seed=0)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("trials")
    collect(out, 24, seed=5, progress=False)
    return out


@pytest.fixture(scope="module")
def bundle_path(data_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("bundles")
    return train_bundle_set(data_dir, root, name="soilbin", version="v1", config=CONFIG)


@pytest.fixture(scope="module")
def bundle(bundle_path):
    return ControllerBundle.load(bundle_path)


def test_bundle_set_is_written_under_name_and_version(bundle_path):
    assert bundle_path.name == "v1" and bundle_path.parent.name == "soilbin"
    found = find_bundle_sets(bundle_path.parent.parent)
    assert list(found) == ["soilbin"] and found["soilbin"] == [bundle_path]


def test_bundle_carries_the_data_sets_action_box_drag_step_and_map_shape(bundle, data_dir):
    ds = TrialDataset(data_dir)
    np.testing.assert_array_equal(bundle.action_bounds, ds.scoop_box)
    assert bundle.drag_step == ds.drag_step
    assert bundle.depth_map_shape == ds.map_shape
    assert bundle.soil_names == ["pc1", "pc2"]
    assert bundle.fill_inputs == "proprio" and bundle.proprio_names == ["depth", "dragged"]
    assert bundle.fill_model.input_names == ["pc1", "pc2", "depth", "dragged", "u1", "u2", "u3"]
    assert all(m.n_inputs == 3 for m in bundle.soil_models)


def test_training_splits_by_trial_and_reports_held_out_metrics(bundle):
    t = bundle.manifest["training"]
    assert t["n_train_trials"] + t["n_holdout_trials"] == t["n_trials"] == 24
    assert t["n_holdout_trials"] == 6
    fill = bundle.metrics["fill"]
    assert fill["n_train"] <= CONFIG.fill_points and fill["n_test"] == 6
    assert np.isfinite(fill["nmse"]) and np.isfinite(fill["nlpd"])
    assert fill["nmse"] < 1.0  # better than predicting the training mean
    assert set(bundle.metrics["soil"]) == {"pc1", "pc2"}


def test_encoder_of_the_bundle_explains_the_variance_it_reports(bundle, data_dir):
    maps = TrialDataset(data_dir).all_maps()
    S = bundle.encode(maps)
    assert S.shape == (len(maps), 2) and np.all(np.isfinite(S))
    back = bundle.encoder.inverse_transform(S)
    centred = maps - maps.mean(axis=0)
    explained = 1 - ((back - maps) ** 2).sum() / (centred**2).sum()
    reported = sum(bundle.metrics["encoder"]["explained_variance_ratio"])
    assert explained > 0.8
    assert explained == pytest.approx(reported, abs=0.05)  # fitted on the training trials only


def test_loaded_bundle_predicts_like_the_models_it_holds(bundle, bundle_path):
    again = ControllerBundle.load(bundle_path)
    S = np.array([[0.0, 0.0], [0.05, -0.02]])
    U = bundle.action_bounds.mean(axis=1)[None].repeat(2, 0)
    P = np.array([[0.03, 0.0], [0.02, 0.06]])  # [depth, dragged] (m)
    a = bundle.predict_fill(S, U, depth=P[:, 0], dragged=P[:, 1])
    b = again.predict_fill(S, U, depth=P[:, 0], dragged=P[:, 1])
    np.testing.assert_array_equal(a.mean, b.mean)
    mean, var = bundle.fill_model.predict(np.hstack([S, P, U]))
    np.testing.assert_allclose(a.mean, mean)
    np.testing.assert_allclose(a.var, var)
    m, v = bundle.predict_soil(S, [0.03, 0.06])
    assert m.shape == v.shape == (2, 2) and np.all(v > 0)


def test_decisions_from_the_bundle_respect_its_bounds(bundle):
    d = bundle.decide_transition(np.zeros(2), 0.65, 2 * bundle.drag_step, k=16, depth=0.03,
                                 dragged=0.0)
    assert d.decision in ("scoop", "drag")
    assert len(d.drag_options) == 2
    lo, hi = bundle.action_bounds[:, 0], bundle.action_bounds[:, 1]
    assert np.all(d.scoop.action >= lo - 1e-12) and np.all(d.scoop.action <= hi + 1e-12)


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda b: b.predict_fill([[0.0, 0.0]], [[10.0, 0.0, 0.0]], 0.03, 0.0), "action"),
        (lambda b: b.predict_fill([[0.0, np.nan]], [[0.0, 0.0, 0.0]], 0.03, 0.0), "soil_state"),
        (lambda b: b.predict_fill([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 0.03, 0.0),
         "soil_state"),
        (lambda b: b.predict_fill([[0.0, 0.0]], [[0.0, 0.0, 0.0]]), "penetration_depth"),
        (lambda b: b.predict_fill([[0.0, 0.0]], [[0.0, 0.0, 0.0]], 0.03), "dragged_length"),
        (lambda b: b.predict_fill([[0.0, 0.0]], [[0.0, 0.0, 0.0]], 0.03, -0.1),
         "dragged_length"),
        (lambda b: b.decide_transition([0.0, 0.0], 0.65, 0.1, dragged=0.0), "penetration_depth"),
        (lambda b: b.encode(np.zeros((3, 3))), "depth_map"),
        (lambda b: b.predict_soil([[0.0, 0.0]], [-0.1]), "drag_length"),
        (lambda b: b.optimise_scoop([[0.0, 0.0]], 0.65, bounds=[[0, 1], [0, 1], [0, 1]],
                                    depth=0.03, dragged=0.0), "bounds"),
        (lambda b: b.decide_transition([0.0, 0.0], 2.0, 0.1, depth=0.03, dragged=0.0),
         "target_fill"),
    ],
)
def test_bad_inputs_are_refused_with_the_field_named(bundle, call, field):
    with pytest.raises(InputError) as err:
        call(bundle)
    assert err.value.field == field


def _copy(bundle_path, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(bundle_path, dst)
    return dst


def test_a_bundle_with_an_edited_fill_model_is_refused(bundle_path, tmp_path):
    dst = _copy(bundle_path, tmp_path)
    weights = next((dst / "fill").glob("*.safetensors"))
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256"):
        ControllerBundle.load(dst)


def test_a_bundle_of_another_schema_version_is_refused(bundle_path, tmp_path):
    dst = _copy(bundle_path, tmp_path)
    m = json.loads((dst / "manifest.json").read_text())
    m["schema_version"] = 99
    (dst / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="schema version"):
        ControllerBundle.load(dst)


def test_a_bundle_whose_manifest_disagrees_with_its_encoder_is_refused(bundle_path, tmp_path):
    dst = _copy(bundle_path, tmp_path)
    m = json.loads((dst / "manifest.json").read_text())
    m["soil_names"] = ["pc1", "pc2", "pc3"]
    (dst / "manifest.json").write_text(json.dumps(seal_manifest(m)))  # a consistent writer's
    with pytest.raises(BundleError, match="components"):
        ControllerBundle.load(dst)


def test_a_truncated_manifest_is_refused(bundle_path, tmp_path):
    dst = _copy(bundle_path, tmp_path)
    text = (dst / "manifest.json").read_text()
    (dst / "manifest.json").write_text(text[: len(text) // 2])
    with pytest.raises(BundleError, match="unreadable manifest"):
        ControllerBundle.load(dst)


def test_an_existing_version_is_never_overwritten(data_dir, bundle_path):
    before = (bundle_path / "manifest.json").read_bytes()
    with pytest.raises(BundleError, match="immutable"):
        train_bundle_set(data_dir, bundle_path.parent.parent, name="soilbin", version="v1",
                         config=CONFIG)
    assert (bundle_path / "manifest.json").read_bytes() == before


def test_train_command_prints_a_metrics_table_and_json(data_dir, tmp_path):
    res = CliRunner().invoke(train, ["--data", str(data_dir), "--out", str(tmp_path),
                                     "--fill-points", "30", "--soil-points", "40",
                                     "--model", "homoscedastic"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.strip().splitlines()
    assert lines[0].split() == ["model", "n_train", "n_test", "NMSE", "NLPD", "fit", "iter",
                                "noise", "sd", "ratio"]
    assert [ln.split()[0] for ln in lines[1:4]] == ["fill", "pc1", "pc2"]
    payload = json.loads(lines[-1])
    loaded = ControllerBundle.load(payload["bundle"])
    assert loaded.model_kind == "homoscedastic"


def test_train_with_no_holdout_fits_every_trial_and_reports_no_held_out_scores(data_dir,
                                                                               tmp_path):
    res = CliRunner().invoke(train, ["--data", str(data_dir), "--out", str(tmp_path),
                                     "--fill-points", "500", "--soil-points", "40",
                                     "--holdout", "0", "--model", "homoscedastic"])
    assert res.exit_code == 0, res.output
    fill_row = res.stdout.strip().splitlines()[1].split()
    assert fill_row[:5] == ["fill", "24", "0", "-", "-"]  # one scoop per trial, all 24
    loaded = ControllerBundle.load(json.loads(res.stdout.strip().splitlines()[-1])["bundle"])
    assert loaded.manifest["training"]["n_holdout_trials"] == 0
    fill = loaded.metrics["fill"]
    assert fill["n_train"] == 24 and fill["n_test"] == 0
    assert fill["nmse"] is None and fill["nlpd"] is None  # JSON null, not NaN


def test_train_on_a_folder_without_trials_fails_with_one_clear_line(tmp_path, capsys):
    rc = cli_main(["train", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0
    assert len(err) == 1 and "nothing" in err[0]
    assert not (tmp_path / "b").exists()


def test_training_refuses_a_bad_configuration(data_dir, tmp_path):
    with pytest.raises(InputError):
        train_bundle_set(data_dir, tmp_path, config=TrainConfig(model_kind="forest"))


def test_metrics_table_shows_each_fit_and_warns_about_one_that_did_not_converge():
    from bucketfill.models.training import metrics_table

    ok = {"converged": True, "iterations": 310, "noise_sd_ratio": 2.5}
    bad = {"converged": False, "iterations": 1200, "noise_sd_ratio": 1.0}
    row = {"n_train": 10, "n_test": 3, "nmse": 0.1, "nlpd": -1.0}
    table = metrics_table({"fill": {**row, "fit": ok}, "soil": {"pc1": {**row, "fit": bad}},
                           "warnings": ["soil model pc1: the fit did not converge"]})
    lines = table.splitlines()
    assert lines[1].split()[5:] == ["converged", "310", "2.50"]
    assert lines[2].split()[5:] == ["NOT", "converged", "1200", "1.00"]
    assert lines[-1] == "WARNING: soil model pc1: the fit did not converge"


def test_bundle_metrics_carry_every_models_fit_report(bundle):
    for m in (bundle.metrics["fill"], *bundle.metrics["soil"].values()):
        assert isinstance(m["fit"]["converged"], bool) and m["fit"]["iterations"] > 0
    assert isinstance(bundle.metrics["warnings"], list)


def test_bundle_models_are_fitted_with_lambda_at_its_optimum_by_default(bundle):
    # NumericalSettings.lambda_solver "newton": every λ solve reached its tolerance and the
    # kept λ satisfies METHOD §2's fixed point (the last solve's tolerance is 1e-8; the earlier
    # L-BFGS-B path left residuals of order 1 along K_g's null space)
    for m in (bundle.metrics["fill"], *bundle.metrics["soil"].values()):
        fit = m["fit"]
        assert fit["stages"]["lambda"]["solver"] == "newton"
        assert fit["lambda_unconverged_solves"] == 0
        assert fit["lambda_residual_max"] <= 1e-6
    assert bundle.fill_model.settings.lambda_solver == "newton"


def test_drag_pairs_join_every_earlier_step_to_every_later_one_with_the_length_between():
    from bucketfill.core.trials import TrialRecord
    from bucketfill.models.encoder import PCAEncoder
    from bucketfill.models.training import drag_xy, fill_xy

    rng = np.random.default_rng(0)
    rec = TrialRecord(trial_id=0, seed=1, drag_depth=0.02, drag_lengths=np.full(3, 0.03),
                      maps=rng.normal(size=(4, 4, 5)), u=np.array([0.01, 0.02, 0.03]),
                      fill_factor=0.4)
    enc = PCAEncoder(n_components=2).fit(rec.maps)
    X, Y = drag_xy([rec], enc)
    S = enc.transform(rec.maps)
    assert X.shape == (6, 3) and Y.shape == (6, 2)
    np.testing.assert_allclose(sorted(X[:, 2]), [0.03, 0.03, 0.03, 0.06, 0.06, 0.09])
    i = int(np.argmax(X[:, 2]))  # the only 0.09 pair: first map to last
    np.testing.assert_allclose(X[i, :2], S[0]) and np.testing.assert_allclose(Y[i], S[3])
    Xf, yf = fill_xy([rec], enc, "proprio")
    np.testing.assert_allclose(Xf[0], [*S[3], 0.02, 0.09, 0.01, 0.02, 0.03])
    assert yf.tolist() == [0.4]
    assert fill_xy([rec], enc, "seed")[0].shape == (1, 5)
