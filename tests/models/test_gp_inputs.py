"""Every public GP entry point refuses bad input with an InputError naming the problem."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bucketfill.core.errors import InputError
from bucketfill.models import VHGPR, HomoscedasticGP, NumericalSettings


def _data(n: int = 20) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (n, 2))
    return x, x[:, 0] + 0.1 * rng.standard_normal(n)


@pytest.fixture(scope="module")
def fitted() -> HomoscedasticGP:
    return HomoscedasticGP().fit(*_data())


@pytest.mark.parametrize("cls", [VHGPR, HomoscedasticGP])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_fit_refuses_non_finite_x(cls, bad) -> None:
    x, y = _data()
    x[3, 1] = bad
    with pytest.raises(InputError, match="X has NaN or infinite values"):
        cls().fit(x, y)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_fit_refuses_non_finite_y(bad) -> None:
    x, y = _data()
    y[5] = bad
    with pytest.raises(InputError, match=r"y has NaN or infinite values \(first at index 5\)"):
        VHGPR().fit(x, y)


def test_fit_refuses_one_dimensional_x() -> None:
    x, y = _data()
    with pytest.raises(InputError, match="X must be a 2-D array"):
        VHGPR().fit(x[:, 0], y)


def test_fit_refuses_mismatched_lengths() -> None:
    x, y = _data()
    with pytest.raises(InputError, match="y has 19 values but X has 20 rows"):
        VHGPR().fit(x, y[:-1])


def test_fit_refuses_matrix_y() -> None:
    x, y = _data()
    with pytest.raises(InputError, match="y must be a 1-D array"):
        VHGPR().fit(x, np.stack([y, y], axis=1))


def test_fit_refuses_fewer_than_two_points() -> None:
    x, y = _data()
    with pytest.raises(InputError, match="at least 2 training points"):
        VHGPR().fit(x[:1], y[:1])


def test_fit_refuses_non_numeric_x() -> None:
    with pytest.raises(InputError, match="X must be numeric"):
        VHGPR().fit([["a", "b"], ["c", "d"]], [1.0, 2.0])


def test_fit_refuses_x_width_other_than_input_names() -> None:
    x, y = _data()
    with pytest.raises(InputError, match="X must have 3 columns"):
        VHGPR(input_names=["a", "b", "c"]).fit(x, y)


def test_constructor_refuses_bad_arguments() -> None:
    with pytest.raises(InputError, match="restarts"):
        VHGPR(restarts=-1)
    with pytest.raises(InputError, match="seed"):
        VHGPR(seed=1.5)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="input_names must be unique"):
        VHGPR(input_names=["a", "a"])


def test_settings_refuse_bad_values() -> None:
    with pytest.raises(InputError, match="jitter"):
        NumericalSettings(jitter=-1.0)
    with pytest.raises(InputError, match="quadrature_nodes"):
        NumericalSettings(quadrature_nodes=0)
    with pytest.raises(InputError, match="lengthscale_bounds"):
        NumericalSettings(lengthscale_bounds=(2.0, 1.0))


def test_predict_before_fit_is_refused() -> None:
    with pytest.raises(InputError, match="not fitted"):
        VHGPR().predict(np.zeros((2, 2)))


def test_predict_refuses_wrong_width(fitted) -> None:
    with pytest.raises(InputError, match="X must have 2 columns"):
        fitted.predict(np.zeros((4, 3)))


def test_predict_refuses_nan(fitted) -> None:
    with pytest.raises(InputError, match=r"X has NaN or infinite values \(first in row 1\)"):
        fitted.predict(np.array([[0.0, 0.0], [np.nan, 0.0]]))


def test_log_predictive_density_refuses_mismatched_y(fitted) -> None:
    with pytest.raises(InputError, match="y has 3 values but X has 2 rows"):
        fitted.log_predictive_density(np.zeros((2, 2)), np.zeros(3))


def test_latent_refuses_numpy_input(fitted) -> None:
    with pytest.raises(InputError, match=r"X must be a torch.Tensor"):
        fitted.latent(np.zeros((2, 2)))  # type: ignore[arg-type]


def test_latent_refuses_non_finite_tensor(fitted) -> None:
    with pytest.raises(InputError, match="X has NaN or infinite values"):
        fitted.latent(torch.tensor([[0.0, float("inf")]], dtype=torch.float64))


def test_log_density_refuses_mismatched_lengths(fitted) -> None:
    with pytest.raises(InputError, match="y has 1 values but X has 2 rows"):
        fitted.log_density(torch.zeros(2, 2, dtype=torch.float64),
                           torch.zeros(1, dtype=torch.float64))
