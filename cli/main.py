"""``kittishape``: dense, temporally consistent car shapes from KITTI-style lidar tracks.

The commands, one module per group: :mod:`.complete` (``complete``, ``consistency``,
``report``), :mod:`.simulate` (``simulate``, ``sim-report``, ``sim-dims``, ``make-data``,
``gallery``), :mod:`.research` (``train``, ``evaluate``, ``make-template``, ``benchmark``,
``model-info``). Commands parse options and call the library, which checks and writes.
"""

from __future__ import annotations

import sys

import click
from kittishape.cli import complete, research, simulate

from kittishape import settings
from kittishape.errors import UserError

settings.passive_omp_wait()  # before anything imports torch (the commands import it lazily)


class _Group(click.Group):
    """Turns a :class:`UserError` into one line on stderr and exit status 2."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except UserError as e:
            click.echo(f"kittishape: error: {e}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("kittishape: interrupted (finished tracklets are kept)", err=True)
            sys.exit(130)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="kittishape")
def cli() -> None:
    """Complete sparse, badly aligned lidar observations of tracked cars into dense,
    temporally consistent shapes (Shi et al., "Temporal Point Cloud Completion with Pose
    Disturbance")."""


for _command in (complete.complete, complete.consistency, complete.report, simulate.simulate,
                 simulate.sim_report, simulate.sim_dims, simulate.make_data, simulate.gallery,
                 research.train, research.evaluate, research.make_template, research.benchmark,
                 research.model_info):
    cli.add_command(_command)


def main() -> None:
    cli(prog_name="kittishape")


if __name__ == "__main__":
    main()
