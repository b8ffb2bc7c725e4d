"""Bundles: the reusable layer and the GP model bundles; every bad bundle gets a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy

from bucketfill.core.errors import BundleError, InputError
from bucketfill.models import VHGPR, HomoscedasticGP, data_sha256
from bucketfill.models.bundle import (
    MANIFEST_FILE,
    SCHEMA_VERSION,
    WEIGHTS_FILE,
    read_bundle,
    seal_manifest,
    write_bundle,
)


def _arrays() -> dict[str, np.ndarray]:
    return {"w": np.arange(6.0).reshape(2, 3), "b": np.array(1.5), "i": np.arange(4)}


@pytest.fixture()
def bundle(tmp_path: Path) -> Path:
    return write_bundle(tmp_path / "b", "thing", _arrays(), {"note": "hello"})


def _edit_manifest(path: Path, **changes) -> None:
    """Change manifest fields and seal it again (as a bundle writer would: the checks behind
    the seal must hold on their own)."""
    manifest = json.loads((path / MANIFEST_FILE).read_text())
    manifest.update(changes)
    (path / MANIFEST_FILE).write_text(json.dumps(seal_manifest(manifest)))


def test_a_manifest_edited_without_its_seal_is_refused(bundle: Path) -> None:
    manifest = json.loads((bundle / MANIFEST_FILE).read_text())
    manifest["note"] = "changed"
    (bundle / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="does not match its manifest_sha256"):
        read_bundle(bundle, "thing")


def test_a_manifest_without_its_seal_is_refused(bundle: Path) -> None:
    manifest = json.loads((bundle / MANIFEST_FILE).read_text())
    del manifest["manifest_sha256"]
    (bundle / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="carries no manifest_sha256"):
        read_bundle(bundle, "thing")


def test_write_then_read_round_trips_arrays_and_manifest(bundle: Path) -> None:
    arrays, manifest = read_bundle(bundle, "thing")
    for name, value in _arrays().items():
        np.testing.assert_array_equal(arrays[name], value)
        assert arrays[name].dtype == value.dtype
    assert manifest["note"] == "hello"
    assert manifest["schema_version"] == SCHEMA_VERSION
    assert set(manifest["library_versions"]) >= {"torch", "gpytorch", "numpy"}
    assert manifest["created_at"].endswith("+00:00")


def test_missing_directory_is_refused(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="does not exist"):
        read_bundle(tmp_path / "nope", "thing")


def test_missing_manifest_is_refused(bundle: Path) -> None:
    (bundle / MANIFEST_FILE).unlink()
    with pytest.raises(BundleError, match=r"no manifest\.json"):
        read_bundle(bundle, "thing")


def test_truncated_manifest_is_refused(bundle: Path) -> None:
    text = (bundle / MANIFEST_FILE).read_text()
    (bundle / MANIFEST_FILE).write_text(text[: len(text) // 2])
    with pytest.raises(BundleError, match="not valid JSON"):
        read_bundle(bundle, "thing")


def test_other_schema_version_is_refused(bundle: Path) -> None:
    _edit_manifest(bundle, schema_version=SCHEMA_VERSION + 1)
    with pytest.raises(BundleError, match="schema version 2"):
        read_bundle(bundle, "thing")


def test_other_kind_is_refused(bundle: Path) -> None:
    with pytest.raises(BundleError, match="holds a 'thing', expected a 'other'"):
        read_bundle(bundle, "other")


def test_truncated_weights_are_refused(bundle: Path) -> None:
    data = (bundle / WEIGHTS_FILE).read_bytes()
    (bundle / WEIGHTS_FILE).write_bytes(data[:-7])
    with pytest.raises(BundleError, match="does not match the manifest's sha256"):
        read_bundle(bundle, "thing")


def test_edited_weights_are_refused(bundle: Path) -> None:
    data = bytearray((bundle / WEIGHTS_FILE).read_bytes())
    data[-1] ^= 0xFF
    (bundle / WEIGHTS_FILE).write_bytes(bytes(data))
    with pytest.raises(BundleError, match="truncated or edited"):
        read_bundle(bundle, "thing")


def test_missing_weights_file_is_refused(bundle: Path) -> None:
    (bundle / WEIGHTS_FILE).unlink()
    with pytest.raises(BundleError, match="no weights file"):
        read_bundle(bundle, "thing")


def _replace_weights(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Rewrite the weights consistently with the file hash, so only the array checks remain."""
    import hashlib

    safetensors.numpy.save_file(arrays, str(path / WEIGHTS_FILE))
    digest = hashlib.sha256((path / WEIGHTS_FILE).read_bytes()).hexdigest()
    _edit_manifest(path, weights_sha256=digest)


def test_array_missing_from_weights_is_refused(bundle: Path) -> None:
    arrays = _arrays()
    del arrays["b"]
    _replace_weights(bundle, arrays)
    with pytest.raises(BundleError, match=r"missing \['b'\]"):
        read_bundle(bundle, "thing")


def test_array_with_other_shape_is_refused(bundle: Path) -> None:
    arrays = _arrays()
    arrays["w"] = np.arange(6.0)
    _replace_weights(bundle, arrays)
    with pytest.raises(BundleError, match="array 'w' is float64"):
        read_bundle(bundle, "thing")


def test_array_with_other_values_is_refused(bundle: Path) -> None:
    arrays = _arrays()
    arrays["w"] = arrays["w"] + 1.0
    _replace_weights(bundle, arrays)
    with pytest.raises(BundleError, match="array 'w' does not match its sha256"):
        read_bundle(bundle, "thing")


def test_reserved_manifest_field_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="reserved fields"):
        write_bundle(tmp_path / "b", "thing", _arrays(), {"kind": "x"})


def test_non_bundle_directory_is_not_overwritten(tmp_path: Path) -> None:
    target = tmp_path / "precious"
    target.mkdir()
    (target / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not a bundle"):
        write_bundle(target, "thing", _arrays(), {})
    assert (target / "notes.txt").read_text() == "keep me"


def test_failed_rewrite_leaves_old_bundle_intact(bundle: Path) -> None:
    with pytest.raises(InputError, match="not JSON-serialisable"):
        write_bundle(bundle, "thing", _arrays(), {"bad": object()})
    _, manifest = read_bundle(bundle, "thing")
    assert manifest["note"] == "hello"
    assert not [p for p in bundle.parent.iterdir() if p.name.startswith(".")]


def test_rewrite_replaces_bundle(bundle: Path) -> None:
    write_bundle(bundle, "thing", {"z": np.zeros(2)}, {"note": "new"})
    arrays, manifest = read_bundle(bundle, "thing")
    assert set(arrays) == {"z"} and manifest["note"] == "new"


# ----------------------------------------------------------------------------- model bundles


def _data(n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    x = rng.uniform(0, 3, (n, 2))
    y = np.sin(x[:, 0]) + 0.1 * (1 + x[:, 1]) * rng.standard_normal(n)
    return x, y


@pytest.fixture(scope="module")
def saved_vhgpr(tmp_path_factory) -> tuple[VHGPR, Path]:
    x, y = _data()
    model = VHGPR(seed=0, input_names=["a", "b"]).fit(x, y)
    path = tmp_path_factory.mktemp("models") / "vh"
    model.save(path, metrics={"train": {"nlpd": 1.0}})
    return model, path


@pytest.mark.parametrize("cls", [VHGPR, HomoscedasticGP])
def test_save_load_round_trip_predicts_identically(cls, tmp_path: Path) -> None:
    x, y = _data()
    model = cls(seed=0).fit(x, y)
    model.save(tmp_path / "m")
    loaded = cls.load(tmp_path / "m")
    xs = np.random.default_rng(9).uniform(0, 3, (50, 2))
    for got, want in zip(loaded.predict(xs), model.predict(xs), strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(loaded.log_predictive_density(xs, np.zeros(50)),
                                  model.log_predictive_density(xs, np.zeros(50)))
    assert loaded.bound_ == model.bound_
    assert loaded.input_names == model.input_names


def test_model_manifest_records_provenance(saved_vhgpr) -> None:
    model, path = saved_vhgpr
    manifest = json.loads((path / MANIFEST_FILE).read_text())
    assert manifest["kind"] == "vhgpr"
    assert manifest["input_names"] == ["a", "b"]
    assert manifest["training_data_sha256"] == data_sha256(model.train_X, model.train_y)
    assert manifest["metrics"] == {"train": {"nlpd": 1.0}}
    assert manifest["hyperparameters"]["mu0"] == model.hyperparameters()["mu0"]
    assert manifest["normalisation"]["y_std"] == float(model.train_y.std())


def test_loading_vhgpr_bundle_as_homoscedastic_is_refused(saved_vhgpr) -> None:
    with pytest.raises(BundleError, match="expected a 'homoscedastic'"):
        HomoscedasticGP.load(saved_vhgpr[1])


def _copy(path: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(path, tmp_path / "copy"))


def test_edited_normalisation_is_refused(saved_vhgpr, tmp_path: Path) -> None:
    path = _copy(saved_vhgpr[1], tmp_path)
    manifest = json.loads((path / MANIFEST_FILE).read_text())
    manifest["normalisation"]["y_std"] *= 2
    (path / MANIFEST_FILE).write_text(json.dumps(seal_manifest(manifest)))
    with pytest.raises(BundleError, match="normalisation arrays disagree"):
        VHGPR.load(path)


def test_edited_training_data_hash_is_refused(saved_vhgpr, tmp_path: Path) -> None:
    path = _copy(saved_vhgpr[1], tmp_path)
    _edit_manifest(path, training_data_sha256="0" * 64)
    with pytest.raises(BundleError, match="training_data_sha256"):
        VHGPR.load(path)


def test_manifest_disagreeing_with_arrays_is_refused(saved_vhgpr, tmp_path: Path) -> None:
    path = _copy(saved_vhgpr[1], tmp_path)
    _edit_manifest(path, n_train=39)
    with pytest.raises(BundleError, match="n_train=39"):
        VHGPR.load(path)


def test_manifest_missing_fields_is_refused(saved_vhgpr, tmp_path: Path) -> None:
    path = _copy(saved_vhgpr[1], tmp_path)
    manifest = json.loads((path / MANIFEST_FILE).read_text())
    del manifest["settings"]
    (path / MANIFEST_FILE).write_text(json.dumps(seal_manifest(manifest)))
    with pytest.raises(BundleError, match="missing or has bad fields"):
        VHGPR.load(path)


def test_saving_unfitted_model_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not fitted"):
        VHGPR().save(tmp_path / "m")
