"""Distributed training of :class:`~bucketfill.models.sparse.SparseVHGPR` with ``torchrun``.

Run one process per core (CPU, the gloo backend) or per GPU (nccl)::

    torchrun --standalone --nproc_per_node 2 -m bucketfill.models.distributed \\
        --data train.csv --x-cols x0,x1,x2 --y-col y --out bundle/ --inducing 100

Every process reads the CSV (``bucketfill fit``'s format: a header row, ``--x-cols`` the inputs,
``--y-col`` the output) and computes the same normalisation; rank 0 alone fits the exact
VHGPR of the initialisation, and DDP gives its parameters to the others. Each Adam step draws
one minibatch from a seeded permutation shared by all ranks; rank r computes the loss on its
share (every world-th point), weighted so that DDP's gradient average is the gradient of the
whole minibatch: the steps, and so the fitted hyperparameters, are those of one process with
the same settings (up to the order of floating-point sums). Rank 0 writes the bundle and prints
one JSON line (hyperparameters, ELBO, seconds). Without ``torchrun`` (no ``RANK`` in the
environment) it trains in this one process.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence

import click
import torch

from bucketfill.core.errors import BucketfillError

from .cli import read_csv
from .sparse import DEVICES, SparseSettings, SparseVHGPR


def _start_process_group(device: str) -> bool:
    """Join the process group torchrun describes (env://); False when not under torchrun."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return False
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    backend = "nccl" if use_cuda else "gloo"
    if use_cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    torch.distributed.init_process_group(backend=backend)
    return True


@click.command("distributed-fit")
@click.option("--data", "data_path", required=True, type=click.Path(dir_okay=False),
              help="training CSV with a header row")
@click.option("--x-cols", required=True, help="input columns, comma-separated")
@click.option("--y-col", required=True, help="output column")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="bundle directory to write (rank 0)")
@click.option("--inducing", default=64, show_default=True, type=click.IntRange(min=1),
              help="inducing inputs per latent function")
@click.option("--steps", default=SparseSettings.max_steps, show_default=True,
              type=click.IntRange(min=1), help="Adam steps")
@click.option("--batch", default=SparseSettings.batch_size, show_default=True,
              type=click.IntRange(min=1), help="minibatch size (all ranks together)")
@click.option("--lr", default=SparseSettings.learning_rate, show_default=True,
              type=click.FloatRange(min=0, min_open=True))
@click.option("--init-points", default=SparseSettings.init_points, show_default=True,
              type=click.IntRange(min=2))
@click.option("--device", default="auto", show_default=True, type=click.Choice(DEVICES))
@click.option("--seed", default=0, show_default=True, type=int)
def main(data_path: str, x_cols: str, y_col: str, out: str, inducing: int, steps: int,
         batch: int, lr: float, init_points: int, device: str, seed: int) -> None:
    """Fit a SparseVHGPR on a CSV with DDP over minibatches; rank 0 writes the bundle."""
    distributed = _start_process_group(device)
    try:
        cols = [c.strip() for c in x_cols.split(",") if c.strip()]
        if not cols:
            raise click.BadParameter("name at least one column", param_hint="--x-cols")
        x, y = read_csv(data_path, cols, y_col)
        training = SparseSettings(max_steps=steps, batch_size=batch, learning_rate=lr,
                                  init_points=init_points, device=device)
        started = time.perf_counter()
        model = SparseVHGPR(num_inducing=inducing, seed=seed, input_names=cols,
                            training=training).fit(x, y)
        seconds = time.perf_counter() - started
        rank = torch.distributed.get_rank() if distributed else 0
        if rank == 0:
            model.save(out)
            click.echo(json.dumps({
                "bundle": str(out), "world_size": model.fit_info_["world_size"],
                "hyperparameters": model.hyperparameters(), "bound": model.bound_,
                "elbo_per_point": model.fit_info_["elbo_per_point"], "seconds": seconds,
            }))
            sys.stdout.flush()
    finally:
        if distributed:
            torch.distributed.destroy_process_group()


def run(argv: Sequence[str] | None = None) -> None:
    """Entry point: one line on stderr and exit status 2 for bad input (as the CLI root)."""
    try:
        main.main(args=list(argv) if argv is not None else None, standalone_mode=False)
    except click.exceptions.Abort:
        sys.exit(1)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except BucketfillError as exc:
        click.echo(f"Error: {exc}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    run()
