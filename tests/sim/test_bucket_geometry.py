import numpy as np
import pytest

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import (
    BucketGeometry,
    BucketPose,
    DepthMapSpec,
    bucket_to_world,
    world_to_bucket,
)


def test_struck_capacity_of_the_lab_bucket_is_the_triangle_area_times_width():
    g = BucketGeometry.lab()
    assert g.struck_capacity == pytest.approx(0.5 * 0.135 * 0.1245 * 0.15)


def test_contains_is_true_inside_below_the_struck_line_only():
    g = BucketGeometry.lab()
    inside = g.contains(np.array([0.0, 0.08, -0.05, 0.05]), np.array([0.0, 0.0, -0.04, -0.04]))
    np.testing.assert_array_equal(inside, [True, False, False, True])


def test_pose_transforms_are_inverse_and_rotate_the_edge_up():
    pose = BucketPose(x=0.3, z=0.1, theta=0.7, y=0.02)
    pts = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(world_to_bucket(bucket_to_world(pts, pose), pose), pts,
                               atol=1e-12)
    edge = bucket_to_world(np.array([[0.09, 0.0, -0.0415]]), pose)
    assert edge[0, 2] > 0.1


def test_depth_map_spec_cell_centres_span_its_extent():
    s = DepthMapSpec(x_min=0.0, x_max=0.24, y_min=-0.1, y_max=0.1, rows=24, cols=20)
    c = s.cell_centres()
    assert c.shape == (24, 20, 2)
    assert c[0, 0, 0] == pytest.approx(0.005) and c[-1, -1, 1] == pytest.approx(0.095)
    assert DepthMapSpec.from_dict(s.to_dict()) == s


def test_degenerate_profile_is_refused():
    with pytest.raises(InputError):
        BucketGeometry(profile=np.array([[0, 0], [1, 0], [2, 0]]), width=0.1)
