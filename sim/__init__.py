"""bucketfill.sim: the soil-bucket world (numpy only; it never imports bucketfill.models).

``World(seed=..., params=WorldParams())`` is the simulated rig: a height-field soil bin, a lab
bucket, a fixed depth camera (``world.camera``) and a wrist force/torque sensor.
"""

from bucketfill.sim.params import CameraParams, ForceSensorParams, WorldParams
from bucketfill.sim.world import World

__all__ = ["CameraParams", "ForceSensorParams", "World", "WorldParams"]
