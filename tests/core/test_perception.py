import numpy as np
import pytest

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketPose, DepthMapSpec
from bucketfill.core.perception import depth_map
from bucketfill.sim.world import World

SPEC = DepthMapSpec()


def _plane_cloud(height, pose, n_per_cell=4, seed=0, tilt=(0.0, 0.0)):
    rng = np.random.default_rng(seed)
    n = SPEC.rows * SPEC.cols * n_per_cell
    xb = rng.uniform(SPEC.x_min, SPEC.x_max, n)
    yb = rng.uniform(SPEC.y_min, SPEC.y_max, n)
    z = pose.z + height + tilt[0] * xb + tilt[1] * yb
    return np.stack([pose.x + xb, pose.y + yb, z], axis=1)


def test_flat_plane_maps_to_its_height_above_the_bucket_centre():
    pose = BucketPose(x=0.4, z=0.2, theta=0.0)
    m = depth_map(_plane_cloud(-0.05, pose), pose, SPEC)
    assert m.shape == SPEC.shape
    np.testing.assert_allclose(m, -0.05, atol=1e-12)


def test_map_is_expressed_in_the_rotated_bucket_frame():
    pose = BucketPose(x=0.3, z=0.2, theta=0.3)
    rng = np.random.default_rng(1)
    pb = np.stack([rng.uniform(SPEC.x_min, SPEC.x_max, 5000),
                   rng.uniform(SPEC.y_min, SPEC.y_max, 5000), np.full(5000, 0.02)], axis=1)
    from bucketfill.core.geometry import bucket_to_world
    m = depth_map(bucket_to_world(pb, pose), pose, SPEC)
    np.testing.assert_allclose(m, 0.02, atol=1e-12)


def test_inpainting_fills_masked_holes_of_a_sloped_surface_within_2mm():
    pose = BucketPose(x=0.4, z=0.2, theta=0.0)
    cloud = _plane_cloud(-0.03, pose, n_per_cell=8, tilt=(0.2, -0.1))
    xb, yb = cloud[:, 0] - pose.x, cloud[:, 1] - pose.y
    hole = ((xb > 0.05) & (xb < 0.09) & (yb > -0.03) & (yb < 0.01))
    m = depth_map(cloud[~hole], pose, SPEC)
    centres = SPEC.cell_centres()
    truth = -0.03 + 0.2 * centres[..., 0] - 0.1 * centres[..., 1]
    assert np.all(np.isfinite(m))
    # the max-per-cell value sits within one cell's rise of the centre value
    slack = 0.2 * SPEC.cell_x / 2 + 0.1 * SPEC.cell_y / 2
    err = np.abs(m - truth)
    assert err.max() <= slack + 0.002


def test_cloud_missing_the_region_is_refused():
    pose = BucketPose(x=0.4, z=0.2, theta=0.0)
    far = np.array([[5.0, 5.0, 0.0], [5.1, 5.0, 0.0]])
    with pytest.raises(InputError, match="cells"):
        depth_map(far, pose, SPEC)


@pytest.mark.parametrize("bad", [np.zeros((10, 2)), np.full((4, 3), np.nan)])
def test_malformed_cloud_is_refused(bad):
    with pytest.raises(InputError):
        depth_map(bad, BucketPose(0.4, 0.2, 0.0), SPEC)


def test_malformed_pose_is_refused():
    pose = BucketPose(x=0.4, z=0.2, theta=0.0)
    with pytest.raises(InputError):
        depth_map(_plane_cloud(0.0, pose), [0.4, 0.2], SPEC)


def test_simulated_camera_sees_the_flat_bed_at_the_right_depth_within_its_noise():
    w = World(seed=3)
    pose = w.bucket_pose()
    m = depth_map(w.camera.capture(), pose, SPEC)
    ahead = SPEC.x_centres() > w.params.bucket.cutting_edge[0] + 0.01
    bed = w.params.soil_depth - pose.z
    p = w.params.camera
    rng_m = np.linalg.norm(np.asarray(p.eye) - np.array([pose.x, 0, w.params.soil_depth]))
    sigma = p.noise_base + p.noise_quadratic * rng_m**2
    # each cell keeps the highest of a few noisy points: allow 4 sigma plus the roughness
    assert np.abs(m[ahead] - bed).max() < 4 * sigma + 4 * w.params.roughness
    assert abs(np.median(m[ahead]) - bed) < 2 * sigma
