"""Record the depth camera of a fresh simulated soil bin for the URSim lab profile.

URSim simulates the arm only; there is no camera and no soil. The ``edge-ursim`` service of the
compose file therefore replays (``--camera replay``) one depth frame of the simulated bin, which
is modelled on the lab rig (same bucket, bin and camera placement), and starts each trial at the
pose where the simulated bucket's cutting edge touches that flat soil.

    python docker/record_sim_depth.py OUT.npz [--seed N]

writes the recording (the replay format of :mod:`bucketfill.client.backends.replay`) and prints
the start pose ``x,z,theta`` (m, m, rad in the dig plane) on stdout; with ``--pose-file PATH`` it
also writes that line to PATH.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bucketfill.client.backends.replay import record
from bucketfill.sim.devices import SimDepthCamera, SimRig


def start_pose(rig: SimRig) -> tuple[float, float, float]:
    """The bucket pose with its cutting edge on the flat soil: the simulator's start pose,
    lowered by its free clearance (m, m, rad)."""
    pose = rig.world.bucket_pose()
    return float(pose.x), float(pose.z - rig.params.clearance), float(pose.theta)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="recording to write (.npz)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated bin")
    parser.add_argument("--pose-file", type=Path, default=None,
                        help="also write the start pose line to this file")
    args = parser.parse_args(argv)
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if not args.out.parent.is_dir():
        parser.error(f"directory of {args.out} does not exist")
    rig = SimRig(seed=args.seed)
    camera = SimDepthCamera(rig=rig)
    camera.connect()
    try:
        record(camera, args.out, frames=1)
    finally:
        camera.disconnect()
    line = ",".join(f"{v:.6f}" for v in start_pose(rig))
    if args.pose_file is not None:
        args.pose_file.write_text(line + "\n", encoding="utf-8")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
