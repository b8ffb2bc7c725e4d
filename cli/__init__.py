"""The ``bucketfill`` command: the composition root.

It only wires together the commands each part defines; it holds no logic of its own. Commands are
imported lazily so that ``bucketfill --help`` stays fast and a part's heavy imports (torch) load
only when one of its commands runs.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

import click

from bucketfill.core.errors import BucketfillError

# command name -> "module:attribute" of a click command or group
_COMMANDS: dict[str, str] = {
    "fit": "bucketfill.models.cli:fit",
    "evaluate": "bucketfill.models.cli:evaluate",
    "sim": "bucketfill.sim.cli:sim",
    "train": "bucketfill.models.training:train",
    "experiment": "bucketfill.experiments.cli:experiment",
    "serve": "bucketfill.service.cli:serve",
    "demo": "bucketfill.experiments.demo:demo",
}


def _available(target: str) -> bool:
    try:
        return importlib.util.find_spec(target.split(":")[0]) is not None
    except ModuleNotFoundError:
        return False


class _LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(name for name, target in _COMMANDS.items() if _available(target))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        target = _COMMANDS.get(cmd_name)
        if target is None:
            return None
        module_name, attr = target.split(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:  # a part not built yet
            raise click.ClickException(f"command {cmd_name!r} is not available: {exc}") from exc
        command = getattr(module, attr)
        assert isinstance(command, click.Command)
        return command


@click.group(cls=_LazyGroup)
@click.version_option(package_name="bucketfill")
def cli() -> None:
    """bucketfill: data-driven bucket-filling control for autonomous excavators."""


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the CLI, turning bucketfill errors into one clear line and exit 2."""
    try:
        cli.main(args=argv, standalone_mode=False)
    except click.exceptions.Exit as exc:
        return int(exc.exit_code)
    except click.Abort:
        click.echo("aborted", err=True)
        return 130
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except BucketfillError as exc:
        where = f" ({exc.field})" if exc.field else ""
        click.echo(f"error{where}: {exc.message}", err=True)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
