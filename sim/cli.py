"""``bucketfill sim``: collect training data in the simulated world; the variance study."""

from __future__ import annotations

import click

from bucketfill.core.trials import TrialDataset
from bucketfill.sim.collector import CollectSettings, explained_variance_ratio, hetero_study
from bucketfill.sim.collector import collect as _collect
from bucketfill.sim.options import boundary_share_option, focus_share_option


@click.group()
def sim() -> None:
    """The simulated soil bin: data collection and studies."""


@sim.command("collect")
@click.option("--trials", type=click.IntRange(min=0), required=True, help="Number of trials.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--out", type=click.Path(file_okay=False), required=True,
              help="Data-set directory (created, or resumed if it exists).")
@boundary_share_option
@focus_share_option
@click.option("--progress/--no-progress", default=True, show_default=True)
def collect_cmd(trials: int, seed: int, out: str, boundary_share: float, focus_share: float,
                progress: bool) -> None:
    """Run random trials into a resumable data set; print the PCA explained variance."""
    design = CollectSettings(boundary_share=boundary_share, focus_share=focus_share)
    res = _collect(out, trials, seed, settings=design, progress=progress)
    ds = TrialDataset(out)
    click.echo(f"{res.written} trials written, {res.skipped} already present; "
               f"{len(ds)} in {out}")
    maps = ds.all_maps()
    if len(maps) >= 3:
        ratio = explained_variance_ratio(maps)
        click.echo(f"PCA of {len(maps)} depth maps: first component {ratio[0]:.1%}, first two "
                   f"{ratio[:2].sum():.1%}, first three {ratio[:3].sum():.1%} of the variance")
        _, _, y = ds.to_scoop_data()
        click.echo(f"fill factor: mean {y.mean():.3f}, range [{y.min():.3f}, {y.max():.3f}]")


@sim.command("hetero")
@click.option("--repeats", type=click.IntRange(min=2), default=30, show_default=True)
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--progress/--no-progress", default=True, show_default=True)
def hetero_cmd(repeats: int, seed: int, progress: bool) -> None:
    """Long/short drag x deep/shallow scoop, repeated; pairwise F-tests of the fill variances."""
    res = hetero_study(repeats=repeats, seed=seed, progress=progress)
    click.echo(res.table())


def _float_list(_ctx: click.Context, param: click.Parameter, text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise click.BadParameter(f"comma-separated numbers expected, got {text!r}",
                                 param=param) from None
    if not vals:
        raise click.BadParameter("give at least one number", param=param)
    return vals


@sim.command("reach")
@click.option("--depths", default="0.005,0.0075,0.01,0.02,0.03,0.05",
              show_default=True, callback=_float_list,
              help="Penetration depths (m), comma-separated.")
@click.option("--targets", default="0.40,0.65,0.95", show_default=True, callback=_float_list,
              help="Fill factors to report the fewest drag steps for.")
@click.option("--worlds", type=click.IntRange(min=1), default=2, show_default=True,
              help="Seeded worlds per depth.")
@click.option("--replays", type=click.IntRange(min=1), default=2, show_default=True,
              help="Random replays of each scoop (the mean is scored).")
@click.option("--grid", type=click.IntRange(min=2), default=3, show_default=True,
              help="Scoops per axis of the grid over the scoop box.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Also write the results as JSON here.")
def reach_cmd(depths: tuple[float, ...], targets: tuple[float, ...], worlds: int, replays: int,
              grid: int, seed: int, json_path: str | None) -> None:
    """The largest fill any drag count and scoop gets from each penetration depth."""
    import json
    from pathlib import Path

    from bucketfill.sim.reach import reach, reach_table

    res = reach(depths, worlds=worlds, replays=replays, grid=grid, seed=seed)
    click.echo(reach_table(res, targets))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(
            {"worlds": worlds, "replays": replays, "grid": grid, "seed": seed,
             "depths": [r.to_dict() for r in res]}, indent=2) + "\n")
        click.echo(f"written: {json_path}")
