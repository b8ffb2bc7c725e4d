"""``bucketfill-edge``: the edge client's command line (run, collect, export).

- ``run``: closed-loop trials against the model service (``--service URL``), logged to
  ``--log``; a summary table at the end (fill achieved against target, decisions, faults).
- ``collect``: random trials for training (no service), logged and/or written as a trial data
  set (``--out``, the format ``bucketfill train`` reads).
- ``export``: the finished trials of a log as a trial data set, or uploaded to a fleet's central
  trial store (``--out postgresql://...``, :mod:`bucketfill.core.trialstore_pg`).

Everything is validated before anything moves: backend names, the service URL, the target, the
log path, then the service is probed (``GET /readyz``; ``run --wait-ready SECONDS`` waits that
long, with back-off, for a service that is still starting or not yet reachable) and only then
are the devices connected.
A bad configuration prints ONE line on stderr (``error: ...``) and exits with status 2; a run
cut short by an aborted trial exits with status 1; an export that skipped damaged trials (rows
not matching their digests, implausible values) after writing the others exits with status 3.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import click
import numpy as np

from bucketfill.core.errors import BucketfillError, InputError
from bucketfill.core.exploration import DEFAULT_FOCUS_SHARE
from bucketfill.core.limits import MAX_TARGET_FILL

ROBOTS = ("sim", "ur10e")
#: Random collection trials have no target; the log records this nominal one (their config's
#: ``controller`` is ``"random"``).
COLLECT_NOMINAL_TARGET = 0.5
CAMERAS = ("sim", "realsense", "replay")
#: Exit status of an export that skipped damaged trials (the others are written).
EXIT_DAMAGED = 3
#: Default of ``run --wait-ready``: how long a client that starts with (or before) the service
#: waits for it to become ready (s); the service image loads its bundles in well under this.
WAIT_READY_S = 60.0


# ---------------------------------------------------------------------------------------------
# Validation helpers (all raise InputError with one clear message)


def _backend(kind: str, name: str, known: Sequence[str]) -> str:
    if name not in known:
        raise InputError(f"unknown {kind} backend {name!r} (known: {', '.join(known)})",
                         field=kind)
    return name


def _target(value: float) -> float:
    if not (math.isfinite(value) and 0.0 < value <= MAX_TARGET_FILL):
        raise InputError(f"target fill factor must be a fraction in (0, {MAX_TARGET_FILL:g}], "
                         f"got {value:g} "
                         "(0.65 = 65 %)", field="target")
    return float(value)


def _log_path(path: str, *, must_exist: bool = False) -> Path:
    p = Path(path)
    if p.is_dir():
        raise InputError(f"trial log {p} is a directory", field="log")
    if not p.parent.exists():
        raise InputError(f"directory of trial log {p} does not exist", field="log")
    if must_exist and not p.is_file():
        raise InputError(f"trial log {p} does not exist", field="log")
    return p


def _pose(text: str | None) -> Any:
    if text is None:
        return None
    from bucketfill.core.geometry import BucketPose

    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) not in (2, 3) or not all(math.isfinite(v) for v in parts):
        raise InputError(f"start pose must be 'x,z' or 'x,z,theta' (m, rad), got {text!r}",
                         field="start_pose")
    return BucketPose(parts[0], parts[1], parts[2] if len(parts) == 3 else 0.0)


class _Devices:
    """The robot, the camera and (for the simulator) the rig, built but not connected."""

    def __init__(self, robot_name: str, camera_name: str, seed: int, robot_host: str | None,
                 replay: str | None) -> None:
        from bucketfill.core.devices import make_camera, make_robot

        _backend("robot", robot_name, ROBOTS)
        _backend("camera", camera_name, CAMERAS)
        if (robot_name == "sim") != (camera_name == "sim"):
            raise InputError("the sim robot and the sim camera go together (one simulated "
                             "world): use --robot sim --camera sim", field="camera")
        self.rig: Any = None
        if robot_name == "sim":
            # one simulated world for both: the sim robot builds it, the sim camera shares it,
            # and it describes its own rig (the simulator is found by name, never imported)
            self.robot = make_robot("sim", seed=seed)
            self.rig = self.robot.rig  # type: ignore[attr-defined]
            self.camera = make_camera("sim", rig=self.rig)
            self.spec = self.rig.rig_spec()
        else:
            from bucketfill.core.rig import LAB_RIG, load_rig

            if not robot_host:
                raise InputError("--robot ur10e needs --robot-host (the controller's address)",
                                 field="robot_host")
            lab = load_rig(LAB_RIG)
            self.spec = dataclasses.replace(
                lab, world={**lab.world, "host": robot_host, "camera": camera_name})
            self.robot = make_robot("ur10e", host=robot_host)
            if camera_name == "replay":
                if not replay:
                    raise InputError("--camera replay needs --replay FILE", field="replay")
                self.camera = make_camera("replay", path=replay, loop=True)
            else:
                self.camera = make_camera(camera_name)

    def prepare(self) -> Callable[[Any], None] | None:
        if self.rig is None:
            return None
        rig = self.rig

        def reset(plan: Any) -> None:
            rig.reset(plan.seed)

        return reset

    def connect(self) -> None:
        self.camera.connect()
        self.robot.connect()

    def close(self) -> None:
        try:
            self.robot.disconnect()
        finally:
            self.camera.disconnect()


def _fits_the_model(facts: Any, spec: Any, samples: int | None) -> None:
    """Refuse, before anything moves, the settings that the model service would refuse in the
    middle of a trial: ``--samples`` over its limit, a rig stroke allowing more drag options than
    it takes, depth maps of another shape than the model's; and a rig that is not the model's:
    another drag step, or a model whose scoop box reaches outside the rig's (``facts``: the
    service client's ``ModelFacts``, ``spec``: the rig's ``RigSpec``)."""
    if samples is not None and samples > facts.max_samples:
        raise InputError(f"--samples {samples} is over the service's limit of "
                         f"{facts.max_samples} importance samples", field="samples")
    options = spec.stroke / facts.drag_step
    if options >= facts.max_drag_options + 1:
        raise InputError(f"the rig's stroke {spec.stroke:g} m allows {int(options)} drag steps of "
                         f"model {facts.name}'s {facts.drag_step:g} m; the service takes at most "
                         f"{facts.max_drag_options}", field="stroke")
    if tuple(spec.spec.shape) != tuple(facts.depth_map_shape):
        rows, cols = facts.depth_map_shape
        raise InputError(f"the rig's depth maps are {spec.spec.rows}×{spec.spec.cols} cells, "
                         f"model {facts.name} takes {rows}×{cols}", field="depth_map")
    if abs(spec.drag_step - facts.drag_step) > 1e-9:
        raise InputError(f"the rig drags in steps of {spec.drag_step:g} m, model {facts.name} "
                         f"was trained on steps of {facts.drag_step:g} m", field="drag_step")
    if facts.action_bounds is not None:
        model_box, rig_box = np.asarray(facts.action_bounds), spec.scoop_box_array
        if np.any(model_box[:, 0] < rig_box[:, 0] - 1e-9) or \
                np.any(model_box[:, 1] > rig_box[:, 1] + 1e-9):
            raise InputError(f"model {facts.name}'s scoop actions {model_box.tolist()} m reach "
                             f"outside the rig's box {rig_box.tolist()} m", field="scoop_box")


def _notice(line: str) -> None:
    click.echo(line, err=True)


def _tracer(enabled: bool) -> Callable[[int, int, str], None] | None:
    if not enabled:
        return None

    def trace(trial: int, index: int, kind: str) -> None:
        sys.stderr.write(json.dumps({"trial": trial, "step": index, "kind": kind}) + "\n")
        sys.stderr.flush()

    return trace


# ---------------------------------------------------------------------------------------------
# Commands


@click.group()
@click.version_option(package_name="bucketfill")
def edge() -> None:
    """bucketfill-edge: the excavator's client (camera, arm, service, trial log)."""


_common = [
    click.option("--robot", "robot_name", default="sim", show_default=True,
                 help=f"Robot backend: {' | '.join(ROBOTS)}."),
    click.option("--camera", "camera_name", default="sim", show_default=True,
                 help=f"Camera backend: {' | '.join(CAMERAS)}."),
    click.option("--robot-host", default=None, help="UR controller address (--robot ur10e)."),
    click.option("--replay", default=None, help="Recording for --camera replay."),
    click.option("--start-pose", default=None,
                 help="x,z[,theta] of the bucket at the start of each trial, its cutting edge "
                      "on the soil (real arm; the simulator resets itself)."),
    click.option("--trials", type=int, default=1, show_default=True, help="Number of trials."),
    click.option("--seed", type=int, default=0, show_default=True,
                 help="Seed of the trial plans (and the simulated worlds)."),
    click.option("--progress/--no-progress", default=True, show_default=True,
                 help="Progress bar on stderr."),
    click.option("--trace", is_flag=True, help="One JSON line on stderr per committed step."),
]


def _with_common(f: Callable[..., Any]) -> Callable[..., Any]:
    for opt in reversed(_common):
        f = opt(f)
    return f


def _count(trials: int, seed: int) -> None:
    if trials < 0:
        raise InputError(f"--trials must be >= 0, got {trials}", field="trials")
    if seed < 0:
        raise InputError(f"--seed must be >= 0, got {seed}", field="seed")


@edge.command("run")
@click.option("--service", "service_url", required=True, help="Model service base URL.")
@click.option("--target", type=float, required=True, help="Target fill factor (fraction).")
@click.option("--log", "log", required=True, help="Trial log (SQLite; created if missing).")
@click.option("--fallback", default="stop", show_default=True,
              help="When the service fails: stop (abort safely) | heuristic (finish locally).")
@click.option("--token", default=None, envvar="BUCKETFILL_TOKEN",
              help="Bearer token of the service (env BUCKETFILL_TOKEN).")
@click.option("--model", "model_name", default=None, help="Bundle-set name on the service.")
@click.option("--depth", type=float, default=0.03, show_default=True,
              help="Penetration depth (m) of every trial.")
@click.option("--random-depth", is_flag=True, help="Draw each trial's depth in --depth-range.")
@click.option("--depth-range", type=(float, float), default=(0.005, 0.05), show_default=True,
              help="Range (m) of --random-depth.")
@click.option("--samples", type=int, default=None,
              help="Importance samples per drag option (default: the service's decision "
              "sampler, the quadrature unless set otherwise).")
@click.option("--deadline", type=float, default=30.0, show_default=True,
              help="Deadline of each service call (s), retries included.")
@click.option("--wait-ready", "wait_ready", type=float, default=WAIT_READY_S, show_default=True,
              envvar="BUCKETFILL_WAIT_READY",
              help="Wait up to this long (s) for the service to become ready, asking GET "
                   "/readyz with back-off while it is unreachable or not ready (a container "
                   "that starts before the service); 0 = ask once (env BUCKETFILL_WAIT_READY).")
@_with_common
def run_cmd(service_url: str, target: float, log: str, fallback: str, token: str | None,
            model_name: str | None, depth: float, random_depth: bool,
            depth_range: tuple[float, float], samples: int | None, deadline: float,
            wait_ready: float, robot_name: str, camera_name: str, robot_host: str | None,
            replay: str | None, start_pose: str | None, trials: int, seed: int,
            progress: bool, trace: bool) -> None:
    """Closed-loop trials: observe, ask the service, drag or scoop, weigh, log."""
    from bucketfill.client.loop import (
        FALLBACKS,
        DigLoop,
        LoopSettings,
        ServiceController,
        make_plans,
        summary_table,
    )
    from bucketfill.client.service_client import ServiceClient, ServiceClientSettings
    from bucketfill.client.store import TrialStore

    # 1. validate everything that needs no I/O
    _target(target)
    _count(trials, seed)
    if fallback not in FALLBACKS:
        raise InputError(f"--fallback must be one of {', '.join(FALLBACKS)}, got {fallback!r}",
                         field="fallback")
    if not (math.isfinite(deadline) and deadline > 0):
        raise InputError(f"--deadline must be > 0 s, got {deadline:g}", field="deadline")
    if samples is not None and samples < 1:
        raise InputError(f"--samples must be an integer >= 1, got {samples}", field="samples")
    if not (math.isfinite(wait_ready) and wait_ready >= 0):
        raise InputError(f"--wait-ready must be a number of seconds >= 0, got {wait_ready:g}",
                         field="wait_ready")
    client_settings = ServiceClientSettings(deadline_s=deadline,
                                            read_timeout_s=min(15.0, deadline))
    client = ServiceClient(service_url, token=token, model=model_name, settings=client_settings)
    log_path = _log_path(log)
    devices = _Devices(robot_name, camera_name, seed, robot_host, replay)
    pose = _pose(start_pose)
    if robot_name == "ur10e" and pose is None:
        raise InputError("--robot ur10e needs --start-pose x,z[,theta]", field="start_pose")
    plans = make_plans(devices.spec, target, trials, depth=None if random_depth else depth,
                       depth_range=depth_range if random_depth else None, seed=seed)
    # 2. the service must answer, accept the token and know the model before anything moves
    if wait_ready > 0:
        client.wait_ready(wait_ready, on_wait=_notice if sys.stderr.isatty() else None)
    else:
        client.probe()
    _fits_the_model(client.check_access(), devices.spec, samples)
    # 3. devices, log, run
    with TrialStore(log_path) as store:
        store.check_pages()
        store.close_interrupted()
        devices.connect()
        try:
            loop = DigLoop(devices.robot, devices.camera, store,
                           ServiceController(client, samples=samples), devices.spec,
                           fallback=fallback, settings=LoopSettings(service_deadline_s=deadline),
                           prepare_trial=devices.prepare(), on_step=_tracer(trace),
                           run_config={"command": "run", "service": client.base_url,
                                       "seed": seed},
                           run_seed=seed, start_pose=pose)
            outcomes = loop.run(plans, progress=progress, desc=f"target {target:g}")
        finally:
            devices.close()
            client.close()
    click.echo(summary_table(outcomes))
    if len(outcomes) < len(plans) or any(o.status == "aborted" for o in outcomes):
        click.echo(f"run cut short: {sum(o.status != 'aborted' for o in outcomes)} of "
                   f"{len(plans)} trials finished", err=True)
        raise SystemExit(1)


@edge.command("collect")
@click.option("--log", "log", default=None, help="Trial log (SQLite) to write.")
@click.option("--out", "out", default=None, help="Trial data set folder to write.")
@click.option("--depth-range", type=(float, float), default=(0.005, 0.05), show_default=True,
              help="Penetration depths (m), inside the rig's allowed depths.")
@click.option("--depth-bins", type=int, default=5, show_default=True,
              help="Stratify the depths in this many equal bins (0: uniform), as bucketfill sim "
                   "collect does.")
@click.option("--min-steps", type=int, default=0, show_default=True)
@click.option("--max-steps", type=int, default=None, help="Default: as the stroke allows.")
@click.option("--focus-share", type=float, default=DEFAULT_FOCUS_SHARE, show_default=True,
              help="Share of the trials that scoop straight after a penetration in the deepest "
                   "depth bin instead of in their stratum, as bucketfill sim collect does "
                   "(0: none).")
@_with_common
def collect_cmd(log: str | None, out: str | None, depth_range: tuple[float, float],
                depth_bins: int, min_steps: int, max_steps: int | None, focus_share: float,
                robot_name: str,
                camera_name: str,
                robot_host: str | None, replay: str | None, start_pose: str | None,
                trials: int, seed: int, progress: bool, trace: bool) -> None:
    """Random trials for training (random depth, drag steps and scoop), no service: the
    exploration trial of bucketfill.core.exploration, the one bucketfill sim collect runs."""
    from bucketfill.client.loop import DigLoop, summary_table
    from bucketfill.client.store import TrialStore
    from bucketfill.core.exploration import (
        ExplorationSettings,
        collection_manifest,
        plan_exploration,
    )

    if log is None and out is None:
        raise InputError("give --log PATH and/or --out DIR", field="out")
    _count(trials, seed)
    devices = _Devices(robot_name, camera_name, seed, robot_host, replay)
    pose = _pose(start_pose)
    if robot_name == "ur10e" and pose is None:
        raise InputError("--robot ur10e needs --start-pose x,z[,theta]", field="start_pose")
    explore = ExplorationSettings(depth_range=depth_range, min_steps=min_steps,
                                  max_steps=max_steps, spec=devices.spec.spec,
                                  depth_bins=depth_bins, focus_share=focus_share)
    explore.check(devices.spec)
    plans = [plan_exploration(i, seed, devices.spec, explore) for i in range(trials)]
    dataset = collection_manifest(devices.spec, seed, explore)
    if out is not None:
        from bucketfill.core.trials import TrialWriter

        TrialWriter(out, dataset)  # refuses another data set up front
    tmp = None
    if log is None:
        tmp = tempfile.TemporaryDirectory(prefix="bucketfill-collect-")
        log_path = Path(tmp.name) / "trials.sqlite"
    else:
        log_path = _log_path(log)
    written = 0
    try:
        with TrialStore(log_path) as store:
            store.check_pages()
            store.close_interrupted()

            def exported(outcome_tid: int) -> None:
                nonlocal written
                if out is not None:
                    written += store.export(out, trial_ids=[outcome_tid]).written

            bar: Any = None
            outcomes = []
            devices.connect()
            try:
                loop = DigLoop(devices.robot, devices.camera, store, None, devices.spec,
                               prepare_trial=devices.prepare(), on_step=_tracer(trace),
                               run_config={"command": "collect", "seed": seed}, run_seed=seed,
                               start_pose=pose, dataset=dataset)
                if progress:
                    from tqdm import tqdm

                    bar = tqdm(total=len(plans), unit="trial", desc="collect")
                for plan in plans:
                    outcome = loop.run_exploration(plan, target=COLLECT_NOMINAL_TARGET)
                    outcomes.append(outcome)
                    if outcome.status != "aborted":
                        exported(outcome.trial_id)
                    if bar is not None:
                        bar.update(1)
                    if outcome.status == "aborted":
                        break
            finally:
                if bar is not None:
                    bar.close()
                devices.close()
    finally:
        if tmp is not None:
            tmp.cleanup()
    fills = [o.fill_factor for o in outcomes if o.fill_factor is not None]
    click.echo(f"{len(fills)} trials collected" + (f", {written} written to {out}" if out
                                                    else "") + (f", log {log}" if log else ""))
    if fills:
        click.echo(f"fill factor: mean {sum(fills) / len(fills):.3f}, range "
                   f"[{min(fills):.3f}, {max(fills):.3f}]")
    if any(o.status == "aborted" for o in outcomes):
        click.echo(summary_table(outcomes), err=True)
        raise SystemExit(1)


@edge.command("export")
@click.option("--log", "log", required=True, help="Trial log (SQLite).")
@click.option("--out", "out", required=True,
              help="Trial data set folder (created/appended), or the PostgreSQL URL of a fleet's "
                   "central trial store (postgresql://...; needs the fleet extra).")
@click.option("--status", "statuses", default="ok,degraded", show_default=True,
              help="Comma-separated trial statuses to export.")
@click.option("--rig", default=None,
              help="This rig's name in a central store (default: the host name); a log keeps "
                   "one name, so that re-uploading it adds nothing.")
def export_cmd(log: str, out: str, statuses: str, rig: str | None) -> None:
    """Write the finished trials of a log as a training data set (bucketfill train --data), or
    upload them to a central trial store."""
    from bucketfill.client.store import TrialStore
    from bucketfill.core import trialstore_pg as pg

    path = _log_path(log, must_exist=True)
    wanted = tuple(s.strip() for s in statuses.split(",") if s.strip())
    if pg.is_store_url(out):
        pg.check_url(out)
        name = pg.check_rig(rig) if rig is not None else pg.default_rig()
        with TrialStore(path, readonly=True) as store:
            found = store.exportable(statuses=wanted)
        with pg.CentralStore(out, migrate=True) as central:
            up = central.upload(name, found.manifest, found.records, source=str(path.resolve()))
        skipped, damaged = found.skipped, found.damaged
        click.echo(f"{up.written} trials uploaded to {up.store} as rig {up.rig}, {up.present} "
                   f"already there, {len(skipped)} skipped"
                   + (f", {len(damaged)} damaged and skipped" if damaged else ""))
    else:
        if rig is not None:
            raise InputError("--rig names a rig in a central store: give --out a "
                             "postgresql:// URL", field="rig")
        with TrialStore(path, readonly=True) as store:
            res = store.export(out, statuses=wanted)
        skipped, damaged = res.skipped, res.damaged
        click.echo(f"{res.written} trials written to {res.path}, {res.present} already there, "
                   f"{len(skipped)} skipped" + (f", {len(damaged)} damaged and skipped"
                                                if damaged else ""))
    for tid, why in skipped:
        click.echo(f"  skipped trial {tid}: {why}", err=True)
    for tid, why in damaged:
        click.echo(f"  damaged trial {tid} skipped: {' '.join(why.split())}", err=True)
    if damaged:
        raise SystemExit(EXIT_DAMAGED)


def main(argv: list[str] | None = None) -> int:
    """Entry point: bucketfill errors and usage errors become one line on stderr, exit 2."""
    try:
        edge.main(args=argv, prog_name="bucketfill-edge", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return int(exc.exit_code)
    except click.Abort:
        click.echo("aborted", err=True)
        return 130
    except click.UsageError as exc:
        click.echo(f"error: {exc.format_message()}", err=True)
        return 2
    except click.ClickException as exc:
        click.echo(f"error: {exc.format_message()}", err=True)
        return exc.exit_code
    except BucketfillError as exc:
        where = f" ({exc.field})" if exc.field else ""
        text = " ".join(str(exc.message).split())
        click.echo(f"error{where}: {text}", err=True)
        return 2
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
