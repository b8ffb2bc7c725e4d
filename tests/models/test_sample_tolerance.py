"""The look-ahead samples' own gradient tolerance (ControlSettings.sample_gtol): the samples'
optimiser gets it, the executed scoop (the heads) keeps ``gtol``, and at the default the drag
options' costs stay within a small fraction of their own error estimate."""

from dataclasses import replace

import numpy as np
import pytest
from toy_fill import BOUNDS, toy_fill_model, toy_soil_models

from bucketfill.models import VHGPR, control
from bucketfill.models.control import ControlSettings, decide_transition


@pytest.fixture(scope="module")
def model():
    return toy_fill_model(VHGPR)


@pytest.fixture(scope="module")
def soil_models():
    return toy_soil_models()


# the last two have samples whose optimum is inside the box (the others' sit on its faces)
STATES = ((0.3, 0.65), (0.8, 0.95), (1.2, 0.4), (0.5, 0.3), (0.1, 1.2))


def _decide(model, soil_models, s0, y_d, settings):
    return decide_transition(model, soil_models, np.array([s0, 0.5]), y_d, 0.2, 0.025, BOUNDS,
                             settings=settings)


def test_the_samples_get_sample_gtol_and_the_heads_gtol(model, soil_models, monkeypatch):
    seen = []
    real = control._fused_scoop

    def recording(fill_model, S, y_d, bounds, settings, *args, **kwargs):
        seen.append((S.shape[0], settings.gtol, settings.max_iter))
        return real(fill_model, S, y_d, bounds, settings, *args, **kwargs)

    monkeypatch.setattr(control, "_fused_scoop", recording)
    settings = ControlSettings(sample_gtol=3e-6)
    _decide(model, soil_models, 0.3, 0.65, settings)
    samples = [g for b, g, it in seen if it == settings.sample_max_iter]
    heads = [g for b, g, it in seen if it == settings.max_iter]
    assert samples and heads
    assert set(samples) == {3e-6} and set(heads) == {settings.gtol}


def test_none_is_the_scoops_gtol(model, soil_models):
    for s0, y_d in STATES:
        a = _decide(model, soil_models, s0, y_d, ControlSettings(sample_gtol=None))
        b = _decide(model, soil_models, s0, y_d,
                    ControlSettings(sample_gtol=ControlSettings().gtol))
        assert [o.cost for o in a.drag_options] == [o.cost for o in b.drag_options]


def test_the_default_moves_option_costs_by_a_fraction_of_their_error(model, soil_models):
    default = ControlSettings()
    assert default.sample_gtol is not None and default.sample_gtol > default.gtol
    moved = 0.0
    for s0, y_d in STATES:
        tight = _decide(model, soil_models, s0, y_d, replace(default, sample_gtol=None))
        loose = _decide(model, soil_models, s0, y_d, default)
        assert loose.decision == tight.decision
        # the executed scoop is the heads' optimum: untouched
        assert loose.scoop_cost == tight.scoop_cost
        np.testing.assert_array_equal(loose.scoop.action, tight.scoop.action)
        for a, b in zip(tight.drag_options, loose.drag_options, strict=True):
            # each sample is minimised, so a looser stop can only leave it higher
            assert b.cost >= a.cost - 1e-12
            assert b.cost - a.cost <= 0.25 * a.stderr + 1e-12
            moved = max(moved, b.cost - a.cost)
    assert moved > 0  # the states hold samples the looser stop leaves earlier


def test_a_coarse_sample_gtol_changes_the_costs(model, soil_models):
    """The setting reaches the samples: stopping them at their starts raises the costs."""
    tight = _decide(model, soil_models, 0.5, 0.3, ControlSettings(sample_gtol=None))
    coarse = _decide(model, soil_models, 0.5, 0.3, ControlSettings(sample_gtol=10.0))
    diffs = [b.cost - a.cost for a, b in zip(tight.drag_options, coarse.drag_options,
                                             strict=True)]
    assert min(diffs) >= -1e-12 and max(diffs) > 1e-9
