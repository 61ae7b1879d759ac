"""``kittishape``: dense, temporally consistent car shapes from KITTI-style lidar tracks.

The commands, one module per group: :mod:`.complete` (``complete``, ``consistency``,
``report``), :mod:`.simulate` (``simulate``, ``sim-report``, ``sim-dims``, ``make-data``,
``gallery``), :mod:`.research` (``train``, ``evaluate``, ``evaluate-boxes``,
``evaluate-crops``, ``make-template``, ``benchmark``, ``model-info``), :mod:`.products`
(``fuse``, ``export``, ``fuse-eval``, ``fuse-bench``). Commands parse options and call the
library, which checks and writes.
"""

from __future__ import annotations

import errno
import os
import sys

import click
from kittishape.cli import complete, products, research, simulate

from kittishape import settings
from kittishape.errors import UserError, os_error_line

settings.passive_omp_wait()  # before anything imports torch (the commands import it lazily)


class _Group(click.Group):
    """Turns a :class:`UserError`, a bad option and an OSError of the user's situation (a full
    disk, a name too long, a read-only folder: :func:`~kittishape.errors.os_error_line`) into
    one line on stderr and exit status 2; standard output that cannot be written into one line
    and exit status 1 (the outputs are on disk, their report is lost)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except UserError as e:
            _fail(str(e), 2)
        except click.UsageError as e:  # click's own three-line block, as one line
            where = e.ctx.command_path if e.ctx is not None else ctx.command_path
            _fail(f"{e.format_message().rstrip('.')} (see {where} --help)", 2)
        except KeyboardInterrupt:
            click.echo("kittishape: interrupted (finished tracklets are kept)", err=True)
            sys.exit(130)
        except OSError as e:
            if e.errno != errno.EPIPE and _from_stdout(e):
                _fail(f"cannot write to standard output ({e.strerror or e}); the outputs "
                      "were written", 1)
            line = os_error_line(e)
            if line is None:
                raise
            _fail(line, 2)


def _fail(msg: str, code: int):
    click.echo(f"kittishape: error: {msg}", err=True)
    sys.exit(code)


def _from_stdout(e: OSError) -> bool:
    """True if ``e`` came from writing standard output (``click.echo`` without ``err``); then
    standard output is pointed at /dev/null, so that the interpreter's last flush of what is
    left in its buffer does not fail once more."""
    tb = e.__traceback__
    while tb is not None:
        f = tb.tb_frame
        if f.f_code.co_name == "echo" and "click" in f.f_code.co_filename:
            if f.f_locals.get("err"):
                return False
            try:
                null = os.open(os.devnull, os.O_WRONLY)
                os.dup2(null, sys.stdout.fileno())
                os.close(null)
            except (OSError, ValueError, AttributeError):
                pass
            return True
        tb = tb.tb_next
    return False


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="kittishape")
def cli() -> None:
    """Complete sparse, badly aligned lidar observations of tracked cars into dense,
    temporally consistent shapes (Shi et al., "Temporal Point Cloud Completion with Pose
    Disturbance")."""


for _command in (complete.complete, complete.consistency, complete.report, simulate.simulate,
                 simulate.sim_report, simulate.sim_dims, simulate.make_data, simulate.gallery,
                 research.train, research.evaluate, research.evaluate_boxes,
                 research.evaluate_crops, research.make_template, research.benchmark,
                 research.model_info):
    cli.add_command(_command)
products.register(cli)  # fuse, export, fuse-eval, fuse-bench


def main() -> None:
    cli(prog_name="kittishape")


if __name__ == "__main__":
    main()
