"""Benchmark: the simulated world — trials per second and per-call times.

Measures (median of repeats, one process, whatever cores the machine lends): a full collection
trial (penetrate, ~10 drag steps each with a camera capture and perception, scoop, weigh);
one drag step of ``drag_step``; one scoop; one camera capture (render + noise + back-projection);
one depth map (perception). Goal: a full trial <= 0.2 s on one core. References measured in the
same run: a relaxation pass over the whole bin against one over the bucket's window (what the
windowing saves), and a sort-based z-buffer (lexsort by pixel then depth) against the
``np.minimum.at`` one the camera uses.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from bucketfill.core.geometry import DepthMapSpec
from bucketfill.core.perception import depth_map
from bucketfill.core.trials import trial_seed
from bucketfill.sim.collector import CollectSettings, run_trial
from bucketfill.sim.params import WorldParams
from bucketfill.sim.world import World

GOAL_TRIAL_S = 0.2


def _median(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _dragging_world(seed: int) -> World:
    w = World(seed=seed)
    w.penetrate(0.04)
    for _ in range(4):
        w.drag(w.params.drag_step)
    return w


def main() -> dict[str, float]:
    params = WorldParams()
    spec = DepthMapSpec()
    settings = CollectSettings(min_steps=10, max_steps=10, focus_share=0.0)  # fixed workload
    run_trial(0, trial_seed(0, 0), params, settings)  # warm-up
    counter = iter(range(1, 10_000))
    t_trial = _median(lambda: run_trial(0, trial_seed(0, next(counter)), params, settings), 15)

    base = _dragging_world(1)
    worlds = [base.copy() for _ in range(15)]
    it = iter(worlds)
    t_drag = _median(lambda: next(it).drag(params.drag_step), 15)
    worlds = [base.copy() for _ in range(15)]
    it = iter(worlds)
    t_scoop = _median(lambda: next(it).scoop(np.array([0.02, 0.04, 0.03]), settle=False), 15)
    t_capture = _median(base.camera.capture, 30)
    cloud = base.camera.capture()
    pose = base.bucket_pose()
    t_map = _median(lambda: depth_map(cloud, pose, spec), 30)

    # references
    w = base.copy()
    t_full_pass = _median(lambda: w._relax(0, w.nx, 0, w.ny, None, 1), 30) * 1
    i0, i1, _, _ = w._footprint()
    m = round(params.relax_margin / params.cell)
    lo, hi = max(0, i0 - m), min(w.nx, i1 + 3 * m)
    t_win_pass = _median(lambda: w._relax(lo, hi, max(0, w.j0 - m), min(w.ny, w.j1 + m),
                                          None, 1), 30)
    pts = base._scene_points()
    cam = base.camera

    def sort_zbuffer() -> np.ndarray:
        u, v, z = cam.project(pts)
        p = cam.params
        iu, iv = np.rint(u), np.rint(v)
        ok = (z > p.min_range) & (iu >= 0) & (iu < p.width) & (iv >= 0) & (iv < p.height)
        pix = (iv[ok] * p.width + iu[ok]).astype(np.int64)
        zs = z[ok]
        order = np.lexsort((zs, pix))
        first = np.ones(len(order), dtype=bool)
        first[1:] = pix[order][1:] != pix[order][:-1]
        depth = np.full(p.width * p.height, np.nan)
        depth[pix[order][first]] = zs[order][first]
        return depth

    t_sort = _median(sort_zbuffer, 30)
    t_render = _median(lambda: cam.render(pts), 30)

    print("bench_sim: simulated world (median wall-clock, this machine, shared CPU)")
    verdict = "met" if t_trial <= GOAL_TRIAL_S else "MISSED"
    print(f"  full trial (10 drag steps + 11 captures + maps, scoop, weigh): "
          f"{t_trial * 1e3:7.1f} ms  -> {1 / t_trial:5.1f} trials/s "
          f"(goal <= {GOAL_TRIAL_S * 1e3:.0f} ms: {verdict})")
    print(f"  drag step ({params.drag_step * 100:.0f} cm):             {t_drag * 1e3:7.2f} ms")
    print(f"  scoop (u = [0.02, 0.04, 0.03]):      {t_scoop * 1e3:7.2f} ms")
    print(f"  camera capture (render+noise+cloud): {t_capture * 1e3:7.2f} ms")
    print(f"  depth map (perception):              {t_map * 1e3:7.2f} ms")
    print(f"  relaxation pass: whole bin {t_full_pass * 1e3:.3f} ms vs bucket window "
          f"{t_win_pass * 1e3:.3f} ms (x{t_full_pass / t_win_pass:.1f})")
    print(f"  z-buffer: lexsort reference {t_sort * 1e3:.2f} ms vs np.minimum.at render "
          f"{t_render * 1e3:.2f} ms (x{t_sort / t_render:.2f})")
    return {"trial_s": t_trial, "drag_step_s": t_drag, "scoop_s": t_scoop,
            "capture_s": t_capture, "depth_map_s": t_map}


if __name__ == "__main__":
    main()
