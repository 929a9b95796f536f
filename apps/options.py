"""Options shared by the commands, and list options written the way KITTI users write sequence
lists: ``--sequences 00 02 05`` (click takes one value per occurrence of an option, ``--sequences 00
--sequences 02``; both forms work)."""

from __future__ import annotations

import typer
from typer.core import TyperCommand

CONFIG_OPTION = typer.Option(None, "--config", "-c", help="YAML configuration (see 'regrace-slam config')")
WEIGHTS_OPTION = typer.Option(None, "--weights", "-w", help="network weights (default: the shipped ones)")


def spread_list_options(args: list[str], names: tuple[str, ...]) -> list[str]:
    """``--opt a b c`` becomes ``--opt a --opt b --opt c`` for every option in ``names``: the values
    are the tokens up to the next one that starts with ``-`` (or ``--``, after which nothing changes)."""
    out: list[str] = []
    current: str | None = None
    for k, token in enumerate(args):
        if token == "--":
            out.extend(args[k:])
            break
        if token.startswith("-"):
            option, eq, value = token.partition("=")
            current = option if option in names else None
            if current is None:
                out.append(token)
            elif eq:
                out.extend([option, value])
            continue
        out.extend([current, token] if current else [token])
    return out


def list_options_command(*names: str) -> type[TyperCommand]:
    """A command class whose options ``names`` take every value that follows them."""

    class ListOptionsCommand(TyperCommand):
        def parse_args(self, ctx, args: list[str]) -> list[str]:
            return super().parse_args(ctx, spread_list_options(list(args), names))

    return ListOptionsCommand
