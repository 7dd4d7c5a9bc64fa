"""The command line's one layer: running a command, and every option commands share.

As rasterio's ``rio/options.py``: each shared option is declared once here, and its
choices come from the registries (:data:`geotiles.gtiff.COMPRESSIONS`,
:data:`localize.registry.BACKBONES`, ...), never from repeated literals. Outputs
follow one convention: ``-o/--output`` names a file, ``--out-dir`` a folder, and a
catalog is always ``-c/--catalog``.

:func:`run_cli` turns every error the project raises on purpose (any
:class:`geotiles.errors.DusError`) and every usage error into one line on stderr and
exit code 2, an interrupt into exit code 130.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path

import click

from geotiles.errors import DusError, first_line
from geotiles.files import printable
from geotiles.samplers import MIN_WINDOW_PX
from localize.registry import BACKBONES, DEFAULT_BACKBONE, PRECISIONS, RUNTIMES, WEIGHTS

#: The type of every window option: at least the one minimum all stages accept.
WINDOW_PX = click.IntRange(min=MIN_WINDOW_PX)


class FiniteFloat(click.FloatRange):
    """A float option that refuses NaN and infinities (``click.FloatRange`` lets NaN through)."""

    name = "float"

    def convert(self, value, param, ctx):
        import math

        v = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(v):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return super().convert(v, param, ctx)

    def _describe_range(self) -> str:
        # click describes a range with neither bound as "x<=None": an unbounded one says nothing
        return "" if self.min is None and self.max is None else super()._describe_range()


#: Any finite float.
FINITE = FiniteFloat()


def run_cli(group: click.Group, args: Sequence[str] | None = None, prog_name: str = "dus") -> int:
    """Run a click group with one-line errors: exit 2 for bad input, 130 for an interrupt."""
    import logging

    from geotiles import interrupts

    interrupts.install()
    # GDAL's and libtiff's own messages (one per failed scanline on a full disk) are not the
    # command's: its errors are raised, typed, and printed once below
    gdal = logging.getLogger("rasterio")
    gdal.propagate = False
    if not gdal.handlers:
        gdal.addHandler(logging.NullHandler())
    try:
        group.main(args=args, prog_name=prog_name, standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except (click.exceptions.Abort, KeyboardInterrupt) as exc:
        if isinstance(exc.__context__, EOFError):  # click turns an EOFError into Abort too
            click.echo(f"{prog_name}: error: unexpected end of input: {first_line(exc.__context__)}", err=True)
            return 2
        click.echo(f"{prog_name}: interrupted", err=True)
        return 130
    except click.ClickException as exc:
        hint = f" (see '{prog_name} --help')" if isinstance(exc, click.UsageError) else ""
        click.echo(printable(f"{prog_name}: error: {exc.format_message()}{hint}"), err=True)
        return 2
    except DusError as exc:
        # printable: a message that quotes a file name which is not UTF-8 must still print
        click.echo(printable(f"{prog_name}: error: {type(exc).__name__}: {first_line(exc)}"), err=True)
        return 2
    return 0


def _stack(*options: Callable) -> Callable[[Callable], Callable]:
    """One decorator from several (applied so they list in the order given)."""
    return lambda f: functools.reduce(lambda acc, d: d(acc), reversed(options), f)


def progress_printer(quiet: bool) -> Callable[[str, int, int], None] | None:
    """A ``progress(label, done, total)`` callback printing to stderr, or None when quiet."""
    if quiet:
        return None
    return lambda label, done, total: click.echo(f"\r{label}: {done}/{total}", err=True, nl=done == total)


def logger(quiet: bool) -> Callable[[str], None] | None:
    """A ``log(message)`` callback printing to stderr, or None when quiet."""
    return None if quiet else (lambda m: click.echo(m, err=True))


# -- files and folders ----------------------------------------------------------------

quiet_option = click.option("-q", "--quiet", is_flag=True, help="No progress output.")
overwrite_option = click.option("--overwrite", is_flag=True,
                                help="Replace an existing output file (or the files of an output folder).")
json_option = click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
output_option = click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
                             help="Output file.")
catalog_option = click.option("-c", "--catalog", "root", type=click.Path(file_okay=False, path_type=Path),
                              default=Path("."), show_default=True, help="Catalog folder.")
def window_m_option(help_text: str):
    """``--window-m`` (repeatable): store window ground sizes in metres, in the ``window_m`` range of
    :data:`geotiles.quantities.RANGES`; ``help_text`` says whose."""
    from geotiles.quantities import RANGES

    r = RANGES["window_m"]
    return click.option("--window-m", "windows_m", type=FiniteFloat(r.low, r.high), multiple=True,
                        help=help_text + " [default: the index stage's 500 px at zoom 17].")


seed_option = click.option("--seed", type=click.IntRange(0, 2 ** 63 - 1), default=0, show_default=True,
                           help="Seed of every random draw.")


def out_dir_option(help: str, default: Path | None = None) -> Callable[[Callable], Callable]:
    """``--out-dir``: the folder a command writes its files in (required unless it has a default)."""
    return click.option("--out-dir", "out_dir", type=click.Path(file_okay=False, path_type=Path),
                        default=default, required=default is None, show_default=default is not None, help=help)


def existing_file() -> click.Path:
    """An input file that must exist."""
    return click.Path(exists=True, dir_okay=False, path_type=Path)


# -- networks ---------------------------------------------------------------------------

def backbone_option(default: str = DEFAULT_BACKBONE, help: str = "Backbone network.") -> Callable:
    """``--backbone``, one of :data:`localize.registry.BACKBONES` (the demo defaults to the fast one)."""
    return click.option("--backbone", type=click.Choice(BACKBONES), default=default, show_default=True, help=help)


device_option = click.option(
    "--device", default="cpu", show_default=True, type=click.Choice(("auto", "cpu", "cuda", "mps")),
    help="Where the backbone runs: auto is CUDA where there is a GPU, else Apple's MPS, else the CPU.")

runtime_option = click.option(
    "--runtime", default=RUNTIMES[0], show_default=True, type=click.Choice(RUNTIMES),
    help="What runs the backbone's forward pass: torch, or a graph exported from the same weights and run by "
         "ONNX Runtime or OpenVINO (CPU; pip install .[fast]).")
precision_option = click.option(
    "--precision", default=PRECISIONS[0], show_default=True, type=click.Choice(PRECISIONS),
    help="The forward pass's arithmetic: bf16 is several times faster on CPUs with bf16 units (Intel AMX, "
         "AVX512-BF16), its maps within 0.9999 cosine of fp32's (torch or openvino).")
#: ``--device``, ``--runtime`` and ``--precision``: where and how the backbone runs.
backbone_run_options = _stack(device_option, runtime_option, precision_option)

weights_option = click.option(
    "--weights", default="auto", show_default=True, metavar="[" + "|".join(WEIGHTS) + "|PATH]",
    help="Backbone weights: auto (torchvision's file if cached, else packaged), packaged, torchvision, or a "
         "state-dict PATH.")

# -- tile downloads ---------------------------------------------------------------------

download_options = _stack(
    click.option("--workers", type=click.IntRange(1, 64), default=8, show_default=True, help="Concurrent downloads."),
    click.option("--rate", type=FiniteFloat(min=0, min_open=True), default=None,
                 help="At most this many requests per second."),
    click.option("--timeout", type=FiniteFloat(min=0, min_open=True), default=15.0, show_default=True,
                 help="Seconds per request."),
    click.option("--retries", type=click.IntRange(0, 20), default=4, show_default=True,
                 help="Retries on 429/5xx/time-outs, with exponential backoff and jitter."),
    click.option("--cache", "cache_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
                 help="Tile cache folder [default: ~/.cache/dus/tiles, or $DUS_CACHE_DIR/tiles]."),
    click.option("--no-cache", is_flag=True, help="Do not read or write the tile cache."),
    click.option("--user-agent", default=None, help="User-Agent header [default: names this project]."),
)


def make_download_options(workers, rate, timeout, retries, cache_dir, no_cache, user_agent):
    """The :class:`geotiles.downloader.DownloadOptions` that :data:`download_options` asked for."""
    from geotiles.downloader import DEFAULT_USER_AGENT, DownloadOptions
    from geotiles.files import cache_dir as default_cache_dir

    return DownloadOptions(
        workers=workers, rate=rate, timeout=timeout, retries=retries,
        cache_dir=None if no_cache else (cache_dir or default_cache_dir("tiles")),
        user_agent=user_agent or DEFAULT_USER_AGENT,
    )
