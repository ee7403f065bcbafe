import pytest
from pydantic import ValidationError

from omgs_engine.config import OmgsConfig, apply_overrides, load_config, parse_override


def test_defaults_are_the_papers_values():
    cfg = OmgsConfig()
    s = cfg.semantics
    assert (s.scale_levels, s.memory_tau, s.sample_pixels, s.feature_dim) == (4, 0.9, 2000, 16)
    assert (s.weight_rgb, s.weight_corr, s.weight_lang) == (1.0, 0.05, 0.05)
    assert cfg.mapping.mapping_frame_every == 10
    assert cfg.mapping.ssim_lambda == 0.2
    assert cfg.tracking.mast3r.image_size == 512
    assert cfg.tracking.mast3r.huber == 1.345
    assert s.relevancy_negatives == ["object", "things", "stuff", "texture"]


def test_unknown_keys_are_errors(tmp_path):
    with pytest.raises(ValidationError, match="extra"):
        OmgsConfig().merged({"mapping": {"no_such_knob": 1}})
    p = tmp_path / "c.yaml"
    p.write_text("semantics:\n  scale_level: 3\n")
    with pytest.raises(ValidationError):
        load_config(p)


def test_yaml_and_overrides(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("mapping:\n  final_iterations: 7\nsemantics:\n  scale_levels: 3\n")
    cfg = load_config(p, ["mapping.final_iterations=11", "tracking.frontend=mast3r",
                          "tracking.mast3r.checkpoint=m.pth"])
    assert cfg.mapping.final_iterations == 11
    assert cfg.semantics.scale_levels == 3
    assert cfg.tracking.frontend == "mast3r"
    with pytest.raises(ValidationError, match="needs tracking.mast3r.checkpoint"):  # found at load, not per frame
        load_config(p, ["tracking.frontend=mast3r"])
    assert parse_override("a.b=[1, 2]") == {"a": {"b": [1, 2]}}


def test_values_are_validated():
    with pytest.raises(ValidationError):
        OmgsConfig().merged({"semantics": {"scale_levels": 0}})
    with pytest.raises(ValidationError):
        OmgsConfig().merged({"tracking": {"frontend": "orb"}})
    with pytest.raises(ValidationError, match="encoder_path"):
        OmgsConfig().merged({"semantics": {"encoder": "clip"}})
    with pytest.raises(ValueError):
        apply_overrides(OmgsConfig(), ["no_equals_sign"])


def test_missing_config_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "missing.yaml")


def test_choice_names_are_the_config_and_cli_choices():
    """One list of names per choice: the config rejects what the CLI does not offer, and the CLI offers all of it."""
    import argparse
    import typing

    from omgs_engine.choices import Align, Frontend, GraphColour, Renderer, ScaleLevelSpacing, Segmenter, names
    from omgs_engine.cli import BENCH_SEGMENTERS, build_parser

    assert names(Frontend) == ("classical", "mast3r")
    assert names(Segmenter) == ("graph", "graph_depth", "sam")
    with pytest.raises(TypeError, match="not a Literal"):
        names(int)
    with pytest.raises(TypeError, match="not a Literal"):
        names(typing.Literal[1, 2])
    with pytest.raises(ValidationError, match="lab"):
        OmgsConfig.model_validate({"semantics": {"graph_colour": "hsv"}})

    def choices(argv: list[str], dest: str) -> tuple:
        parser = build_parser()
        sub = parser
        for word in argv:  # walk down the sub-command parsers
            action = next(a for a in sub._actions if isinstance(a, argparse._SubParsersAction))
            sub = action.choices[word]
        return tuple(next(a for a in sub._actions if a.dest == dest).choices)

    assert choices(["eval"], "align") == names(Align)
    assert choices(["bench", "render"], "backend") == names(Renderer)
    assert choices(["bench", "track"], "frontend") == names(Frontend)
    assert choices(["bench", "semantics"], "graph_colour") == names(GraphColour)
    assert choices(["bench", "semantics"], "scale_level_spacing") == names(ScaleLevelSpacing)
    # the bench runs without weights: no SAM, and the evaluation-only GT masks besides the config's segmenters
    assert choices(["bench", "semantics"], "segmenter") == BENCH_SEGMENTERS == ("graph", "graph_depth", "gt_masks")


def test_cli_states_config_errors_by_key(capsys):
    from omgs_engine.cli import main

    assert main(["config", "--set", "mapping.nope=1", "--set", "mapping.iterations_per_keyframe=-3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("omgs config: error: invalid configuration: ")
    assert "mapping.nope: Extra inputs are not permitted" in err
    assert "mapping.iterations_per_keyframe: Input should be greater than or equal to 0" in err
    assert "input_value" not in err and "pydantic.dev" not in err and len(err.splitlines()) == 1
