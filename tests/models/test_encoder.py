import numpy as np
import pytest

from bucketfill.core.errors import BundleError, InputError
from bucketfill.models.encoder import PCAEncoder


def _maps(n=60, seed=0):
    rng = np.random.default_rng(seed)
    _, xx = np.meshgrid(np.linspace(0, 1, 6), np.linspace(0, 1, 5), indexing="ij")
    a = rng.normal(size=(n, 1, 1))
    b = rng.normal(size=(n, 1, 1)) * 0.5
    return 0.02 + 0.01 * a * np.ones_like(xx) + 0.01 * b * xx + 1e-5 * rng.normal(size=(n, 6, 5))


def test_round_trip_of_maps_in_the_span_is_exact():
    maps = _maps()
    enc = PCAEncoder(n_components=2).fit(maps)
    back = enc.inverse_transform(enc.transform(maps))
    np.testing.assert_allclose(back, maps, atol=1e-4)


def test_two_components_explain_a_two_factor_family():
    enc = PCAEncoder(n_components=2).fit(_maps())
    assert enc.total_explained_ > 0.999
    assert enc.explained_variance_ratio_[0] > enc.explained_variance_ratio_[1]


def test_explained_variance_target_picks_the_smallest_count():
    maps = _maps()
    assert PCAEncoder(explained_variance=0.5).fit(maps).k == 1
    assert PCAEncoder(explained_variance=0.999).fit(maps).k == 2


def test_states_match_projection_onto_orthonormal_components():
    maps = _maps()
    enc = PCAEncoder(n_components=2).fit(maps)
    c = enc.components_
    np.testing.assert_allclose(c @ c.T, np.eye(2), atol=1e-12)
    s = enc.transform(maps)
    np.testing.assert_allclose(s.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.var(s, axis=0, ddof=1), enc.explained_variance_, rtol=1e-10)


def test_arrays_and_meta_rebuild_the_same_encoder():
    maps = _maps()
    enc = PCAEncoder(explained_variance=0.9).fit(maps)
    again = PCAEncoder.from_arrays(enc.to_arrays(), enc.meta())
    np.testing.assert_array_equal(again.transform(maps), enc.transform(maps))
    assert again.map_shape == enc.map_shape and again.k == enc.k


def test_inconsistent_arrays_are_a_bundle_error():
    enc = PCAEncoder(n_components=2).fit(_maps())
    arrays = enc.to_arrays()
    arrays["components"] = arrays["components"][:, :-1]
    with pytest.raises(BundleError):
        PCAEncoder.from_arrays(arrays, enc.meta())


def test_wrong_map_shape_is_refused():
    enc = PCAEncoder(n_components=2).fit(_maps())
    with pytest.raises(InputError, match="maps"):
        enc.transform(np.zeros((3, 5, 6)))


@pytest.mark.parametrize("kw", [{"n_components": 0}, {"explained_variance": 1.5},
                                {"n_components": 2, "explained_variance": 0.9}])
def test_bad_settings_are_refused(kw):
    with pytest.raises(InputError):
        PCAEncoder(**kw)


def test_unfitted_encoder_refuses_to_transform():
    with pytest.raises(InputError, match="not fitted"):
        PCAEncoder().transform(np.zeros((1, 2, 2)))
