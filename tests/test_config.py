"""The configuration tree: a dumped file documents itself and loads back to the same configuration;
overrides from the command line are validated like a file's, with dotted keys."""

from __future__ import annotations

import pytest
import yaml

from regrace_slam.config import (
    Config,
    ConfigError,
    config_from_dict,
    dump_config,
    load_config,
    with_overrides,
)
from regrace_slam.model.presets import preset_config


@pytest.mark.parametrize("preset", ["reference", "cpu"])
def test_dumped_configuration_loads_back_and_carries_the_descriptions(preset, tmp_path):
    cfg = preset_config(preset)
    text = dump_config(cfg)
    assert config_from_dict(yaml.safe_load(text)) == cfg
    path = tmp_path / "c.yaml"
    path.write_text(text)
    assert load_config(path) == cfg
    description = type(cfg.loops).model_fields["object_features"].description
    assert f"  # {description.split()[0]}" in text  # the field's rationale, above it
    assert "# KISS-ICP settings" in text  # the section's docstring, above the section


def test_overrides_are_validated_with_dotted_keys():
    cfg = with_overrides(Config(), {"simulation.seed": 4, "training.epochs": None})
    assert cfg.simulation.seed == 4 and cfg.training.epochs == Config().training.epochs
    with pytest.raises(ConfigError, match="simulation.seed"):
        with_overrides(Config(), {"simulation.seed": -1})
    with pytest.raises(ConfigError, match="simulation.sequence"):
        with_overrides(Config(), {"simulation.sequence": "../x"})
    with pytest.raises(ConfigError, match="loops.nope: unknown key"):
        with_overrides(Config(), {"loops.nope": 1})


def test_configuration_reference_in_docs_is_the_live_tree():
    """docs/configuration.md is generated from the configuration tree; regenerate it with
    ``regrace-slam config --reference > docs/configuration.md`` when a setting changes."""
    from pathlib import Path

    from regrace_slam.config import config_reference
    from regrace_slam.model.presets import preset_config

    doc = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"
    assert doc.read_text() == config_reference(preset_config("reference"), preset_config("cpu"))


def test_paper_loop_method_sets_the_papers_loop_stage_and_refuses_others(tmp_path):
    from regrace_slam.config import ConfigError, LoopConfig, load_config

    paper = LoopConfig(method="paper")
    assert (paper.matching, paper.object_features, paper.nearest_within) == ("mutual", "riconv", 1.0)
    assert paper.revisit_threshold == 5.0
    cfg = Config()
    cfg.loops.method = "paper"  # by assignment too
    assert cfg.loops.matching == "mutual"
    f = tmp_path / "paper.yaml"
    f.write_text("loops: {method: paper, matching: nearest}\n")
    with pytest.raises(ConfigError, match="method paper fixes matching"):
        load_config(f)
    f.write_text("loops: {method: paper, top_k: 10}\n")  # the rest stays free
    assert load_config(f).loops.top_k == 10 and load_config(f).loops.matching == "mutual"
