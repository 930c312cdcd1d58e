"""The ``tooltipnet`` command line. Each command is a thin function in a module of this package that parses its
options, calls the library and prints; all behaviour lives in the library so the Python API and the CLI agree.

Heavy libraries (torch, moderngl) are imported inside the commands, so ``tooltipnet --help`` stays fast.
"""

from __future__ import annotations

import errno
import importlib
import sys

import typer
from typer.core import TyperGroup

from tooltipnet.errors import TooltipnetError


def fail(message: str) -> "typer.Exit":
    """Print ``error: message`` as one line on stderr and return the exit to raise (code 2)."""
    typer.echo(f"error: {message.splitlines()[0] if message else 'failed'}", err=True)
    return typer.Exit(code=2)


def device_option(what: str = "ToolTipNet's network"):
    """The ``--device`` option of every command that runs the network, checked by
    :func:`tooltipnet.hardware.check_device` before any weights move."""
    return typer.Option("cpu", "--device", help=f"Where {what} runs: cpu, cuda, cuda:N or mps.")


def progress_option(note: str = ""):
    """The ``--progress/--no-progress`` option of every command that works through many masks (a tqdm bar)."""
    return typer.Option(True, "--progress/--no-progress", help=f"Show a progress bar{f' ({note})' if note else ''}.")


def runtime_option():
    """The ``--runtime`` option of every command that runs ToolTipNet (:data:`tooltipnet.models.detector.RUNTIMES`)."""
    return typer.Option("torch", "--runtime", help="torch, onnx or onnx-int8 (onnxruntime on the model.onnx / "
                        "model.int8.onnx beside the weights; the bundled model ships the int8 one, about 2x "
                        "faster on CPUs with VNNI/AMX).")


def calibration_option():
    """The ``--calibration`` option of every command that reports ToolTipNet's confidence
    (:func:`tooltipnet.eval.calibration.resolve_calibration`)."""
    return typer.Option(None, "--calibration", help="Which confidence calibration: flawed (the default, fitted on "
                        "SAM-2-like masks with real-mask flaws), clean (fitted on clean masks: rendered or "
                        "hand-labelled), or a calibration .json of your own ('tooltipnet calibrate-confidence').")


def mask_encoding_option(what: str = "the masks"):
    """The ``--mask-encoding`` option of every command that reads masks (:mod:`tooltipnet.io.masks`)."""
    return typer.Option("auto", "--mask-encoding", help=f"Encoding of {what}: auto, indexed, endovis, colour or "
                        "palette.")


def palette_option(what: str = "the masks"):
    """The ``--palette`` option of every command that reads masks: which value or colour means which part."""
    return typer.Option(None, "--palette", help=f"Which value or colour of {what} is which part: 'gripper=1;"
                        "wrist=2;shaft=3' (SAM 2 object ids in prompt order), 'shaft=R,G,B;wrist=R,G,B;"
                        "gripper=R,G,B', or a YAML file. Several instruments, each part its own id: "
                        "'psm1.gripper=1;psm1.wrist=2;psm1.shaft=3;psm3.gripper=4;...' (instruments, track, "
                        "triangulate and convert-masks then tell them apart by these ids).")


class _Group(TyperGroup):
    """Turns the library's user-facing errors into one line on stderr and exit code 2, for every command.

    Typer 0.29 vendors its own click, so the error is printed here and ``typer.Exit`` carries the code (a
    ``click.ClickException`` from the separate click package would not be recognised)."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except TooltipnetError as exc:
            raise fail(str(exc) or type(exc).__name__) from None
        except KeyboardInterrupt:
            # Not every command keeps what it did: evaluate, baseline and track write at the end (predict and
            # instruments write what they have before the interrupt reaches here).
            typer.echo("interrupted; simulate (run again) and train --resume pick up where they stopped", err=True)
            raise typer.Exit(code=130) from None
        except OSError as exc:
            if exc.errno in (errno.ENOENT, errno.EACCES, errno.EROFS, errno.ENOTDIR, errno.EISDIR, errno.ENOSPC):
                where = f": {exc.filename}" if exc.filename else ""
                raise fail(f"{exc.strerror}{where}") from None
            raise


app = typer.Typer(
    cls=_Group,
    name="tooltipnet",
    help="Find the two jaw tips of a surgical instrument from its part-level segmentation mask.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    # Typer's "rich" mode keeps every line break of a docstring, so the command list broke sentences where the
    # source lines end ("... and an" / "overlay."); "markdown" joins them (no help text here uses rich markup, and
    # plain click help would cut each command's line short).
    rich_markup_mode="markdown",
)

@app.callback()
def _root() -> None:
    """Find the two jaw tips of a surgical instrument from its part-level segmentation mask."""


@app.command()
def version() -> None:
    """Print the installed tooltipnet version."""
    from tooltipnet import __version__

    typer.echo(__version__)


#: Modules of this package that each define ``register(app)``, in the order data flows.
COMMAND_MODULES = ("sim", "evaluation", "model", "downstream", "demo", "realmasks")

for _name in COMMAND_MODULES:
    importlib.import_module(f"{__name__}.{_name}").register(app)


def main() -> None:
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
