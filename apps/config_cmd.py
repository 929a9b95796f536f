"""``regrace-slam config``: print the full configuration (defaults, or a file's over them) as YAML."""

from __future__ import annotations

from pathlib import Path

import typer

from regrace_slam.config import config_reference, dump_config, load_config


def register(app: typer.Typer) -> None:
    @app.command("config")
    def config_command(
        file: Path = typer.Argument(None, help="a YAML file to validate and show merged over the defaults"),
        preset: str = typer.Option(
            "reference", "--preset", help="reference (the method's parameters) or cpu (what 'run' uses)"
        ),
        reference: bool = typer.Option(
            False, "--reference", help="print the Markdown reference of every setting instead"
        ),
    ) -> None:
        """Print the configuration tree as YAML (redirect it to a file to edit it).

        Example: regrace-slam config > my.yaml; edit it; regrace-slam run SEQ --out DIR --config my.yaml"""
        from regrace_slam.model.presets import preset_config

        if reference:
            typer.echo(config_reference(preset_config("reference"), preset_config("cpu")), nl=False)
            return
        typer.echo(dump_config(load_config(file, base=preset_config(preset))), nl=False)
