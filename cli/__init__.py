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

#: Top-level modules that only the ``full`` extra installs (the models, the service, the
#: experiments); the edge install (``bucketfill[edge]``) has none of them.
FULL_ONLY = frozenset({
    "torch", "gpytorch", "linear_operator", "safetensors", "threadpoolctl", "fastapi",
    "starlette", "uvicorn", "pydantic", "pydantic_settings", "pydantic_core",
    "prometheus_client", "matplotlib",
})


def full_install_missing(exc: ModuleNotFoundError, command: str | None) -> str | None:
    """The one line to print when ``exc`` is a module of the ``full`` extra missing from an edge
    install, else None (any other missing module is a real error)."""
    top = (exc.name or "").split(".")[0]
    if top not in FULL_ONLY:
        return None
    what = f"'bucketfill {command}'" if command else "this command"
    return (f"{what} needs the full install (no module {top!r}): install the CPU torch first, "
            "then pip install 'bucketfill[full]' (README, Set up)")


def _command_name(argv: list[str]) -> str | None:
    return next((a for a in argv if a in _COMMANDS), None)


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
        except ModuleNotFoundError as exc:
            line = full_install_missing(exc, cmd_name)
            raise click.ClickException(
                line or f"command {cmd_name!r} is not available: {exc}") from exc
        command = getattr(module, attr)
        assert isinstance(command, click.Command)
        return command


@click.group(cls=_LazyGroup)
@click.version_option(package_name="bucketfill")
def cli() -> None:
    """bucketfill: data-driven bucket-filling control for autonomous excavators."""


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the CLI, turning bucketfill errors into one clear line and exit 2 (a
    command that needs the ``full`` extra on an edge install: one line naming it, exit 1)."""
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        cli.main(args=args, standalone_mode=False)
    except ModuleNotFoundError as exc:  # a command importing the full install's modules late
        line = full_install_missing(exc, _command_name(args))
        if line is None:
            raise
        click.echo(f"Error: {line}", err=True)
        return 1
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
