"""Entry point of the ``regrace-slam`` command. Each command group lives in its own module with a
``register(app)`` function; bad input (``InputError``) becomes one error line and exit code 2."""

from __future__ import annotations

import importlib
import logging
import signal
import sys
import warnings

import typer
from rich.console import Console

from regrace_slam.errors import InputError, InputWarning

app = typer.Typer(
    name="regrace-slam",
    help="LiDAR SLAM with REGRACE loop closures on KITTI-format sequences.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="say why caches are (not) reused, and more"),
) -> None:
    """LiDAR SLAM with REGRACE loop closures on KITTI-format sequences."""
    if verbose:
        from rich.logging import RichHandler

        handler = RichHandler(console=err_console, show_time=False, show_path=False)
        logging.getLogger("regrace_slam").addHandler(handler)
        logging.getLogger("regrace_slam").setLevel(logging.INFO)


COMMAND_MODULES = (
    "apps.config_cmd",
    "apps.run",
    "apps.evaluate",
    "apps.simulate",
    "apps.train",
    "apps.benchmark",
)

for _module in COMMAND_MODULES:
    importlib.import_module(_module).register(app)

err_console = Console(stderr=True)
_default_showwarning = warnings.showwarning


def _show_input_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Recoverable input problems as one line each, like errors; other warnings as Python shows them."""
    if issubclass(category, InputWarning):
        err_console.print(f"[bold yellow]warning:[/] {message}", highlight=False, soft_wrap=True)
    else:
        _default_showwarning(message, category, filename, lineno, file, line)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Python would raise KeyboardInterrupt for SIGINT, so that a command
    unwinds the same way (helpers stopped, no half-written file)."""


_received: list[int] = []  # the terminating signals received (typer turns both into exit code 130)


def _on_sigterm(signum, frame) -> None:
    _received.append(signum)
    raise _Terminated


INTERRUPTED = (
    "interrupted ({signal}): files already written are complete; a SLAM run keeps its cache "
    "in OUT/cache, and the same command with --resume continues from it"
)


def _interrupted(code: int) -> None:
    message = INTERRUPTED.format(signal="SIGTERM" if code == 143 else "SIGINT")
    err_console.print(f"[yellow]{message}[/]", highlight=False, soft_wrap=True)
    sys.exit(code)


def main() -> None:
    warnings.showwarning = _show_input_warning
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        # Without standalone mode typer does not exit by itself: it returns the exit code of a
        # typer.Exit, and turns an interrupt into exit code 130, which must reach the shell.
        code = app(standalone_mode=False)
    except InputError as err:
        err_console.print(f"[bold red]error:[/] {err}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:  # one that arrives outside a command (typer's own returns 130)
        code = 130
    except typer.Exit as ex:
        sys.exit(ex.exit_code)
    except typer.Abort:
        sys.exit(1)
    except Exception as err:
        # Usage errors of typer's click layer know how to show themselves.
        if hasattr(err, "show") and hasattr(err, "exit_code"):
            err.show()
            sys.exit(err.exit_code)
        raise
    if code == 130:
        _interrupted(143 if _received else 130)
    if isinstance(code, int) and code != 0:
        sys.exit(code)


if __name__ == "__main__":
    main()
