"""The flags generated from the config dataclasses (pipelines/cli/from_config.py): help from the field
docstrings, choices from the Literals, defaults from the dataclass, and the config built back."""

from __future__ import annotations

import argparse
import dataclasses
import typing

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.cli import build_parser, main
from pipelines.cli.from_config import field_dest, field_docs, flag_of, literal_choices
from pipelines.cli.model_args import OVERWRITE_HELP, config_from_args
from pipelines.render.config import FlythroughConfig, FlythroughError, Transition
from pipelines.render.context_choice import TRANSITIONS
from pipelines.render.frame_sinks import OUTPUT_FORMATS
from pipelines.training.adapt import PARAM_GROUPS, AdaptConfig
from pipelines.training.train import TrainConfig
from pointweave.model.budget import BUDGET_SETTINGS
from pointweave.options import KNN_BACKENDS, REFINE_LEVELS, RenderPlan


def _sub(command: str) -> argparse.ArgumentParser:
    action = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices[command]


def _by_dest(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {a.dest: a for a in parser._actions if a.option_strings}


# (command, config): the commands whose flags come from that config's fields
GENERATED = [("flythrough", FlythroughConfig), ("render", FlythroughConfig), ("export-ply", FlythroughConfig),
             ("view", FlythroughConfig), ("train", TrainConfig), ("adapt", AdaptConfig)]
# flags shared with every command (the habits), so their help is the shared text, not a field's
HABITS = {"quiet", "json", "output"}
# fields read off a flag of another kind: adapt's --holdout is text ("0,3"), its --seed the model flags'
NOT_GENERATED = {("adapt", "holdout"), ("adapt", "seed")}


def _flagged(command: str, cls) -> list[tuple[dataclasses.Field, argparse.Action]]:
    actions = _by_dest(_sub(command))
    out = []
    for f in dataclasses.fields(cls):
        dest = field_dest(f)
        if dest in actions and (dest not in HABITS or cls is TrainConfig) and (command, f.name) not in NOT_GENERATED:
            out.append((f, actions[dest]))
    return out


def test_every_config_field_has_a_docstring():
    for cls in (FlythroughConfig, TrainConfig, AdaptConfig, RenderPlan):
        docs = field_docs(cls)
        assert set(docs) == {f.name for f in dataclasses.fields(cls)}, cls.__name__
        assert all(docs.values()), cls.__name__


@pytest.mark.parametrize("command, cls", GENERATED, ids=[c for c, _ in GENERATED])
def test_each_flag_has_its_field_docstring_as_help(command, cls):
    flagged = _flagged(command, cls)
    assert len(flagged) >= (2 if cls is AdaptConfig else 10)
    docs = field_docs(cls)
    for f, action in flagged:
        assert action.help.replace("%%", "%") == docs[f.name], (command, f.name)
        assert action.option_strings[:len(flag_of(f))] == list(flag_of(f))


def test_the_shared_overwrite_help_is_the_field_docstring():
    assert field_docs(FlythroughConfig)["overwrite"] == OVERWRITE_HELP


@pytest.mark.parametrize("command, cls", GENERATED, ids=[c for c, _ in GENERATED])
def test_literal_fields_get_exactly_their_choices_and_defaults_come_from_the_dataclass(command, cls):
    hints = typing.get_type_hints(cls)
    for f, action in _flagged(command, cls):
        choices = literal_choices(hints[f.name])
        if choices is not None:
            assert action.choices == list(choices), (command, f.name)
        elif f.name != "trajectory":
            assert action.choices is None
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        assert action.default == default, (command, f.name)


def test_the_literals_agree_with_the_libraries_lists():
    hints = typing.get_type_hints(FlythroughConfig)
    assert literal_choices(hints["transition"]) == typing.get_args(Transition) == ("auto", *TRANSITIONS)
    assert literal_choices(hints["output_format"]) == OUTPUT_FORMATS
    assert literal_choices(hints["refine"]) == tuple(REFINE_LEVELS)
    assert literal_choices(hints["decoder_precision"]) == ("float32", "bfloat16")
    assert literal_choices(hints["trajectory"]) is None  # a named kind or a camera path file: no choices
    assert literal_choices(typing.get_type_hints(AdaptConfig)["params"]) == tuple(PARAM_GROUPS)
    assert literal_choices(typing.get_type_hints(RenderPlan)["knn_backend"]) == KNN_BACKENDS
    help_text = _by_dest(_sub("flythrough"))["point_budget"].help
    assert all(name in help_text for name in BUDGET_SETTINGS)


def test_a_default_parse_builds_the_default_config():
    args = build_parser().parse_args(["flythrough", "in", "-o", "x.mp4"])
    assert config_from_args(args) == FlythroughConfig()
    args = build_parser().parse_args(["train"])
    from pipelines.cli.from_config import config_from_args as build

    assert build(TrainConfig, args) == TrainConfig()


def test_flags_round_trip_to_the_config_built_directly():
    argv = ["flythrough", "in", "-o", "x.mp4", "--memory-budget", "64", "--transition", "crossfade", "--size",
            "64x48", "--encode-size", "64x32", "--K", "7", "--refine", "fast", "--agreement", "off", "--point-budget",
            "stride8", "--fixed-context", "--quiet", "--ply", "p.ply", "--adapt-seconds", "1.5", "--seed", "3"]
    cfg = config_from_args(build_parser().parse_args(argv))
    assert cfg == FlythroughConfig(memory_budget_mb=64.0, transition="crossfade", size=(48, 64), encode_size=(32, 64),
                                   K=7, refine="fast", agreement="off", point_budget="stride8", fixed_context=True,
                                   progress=False, ply="p.ply", adapt_seconds=1.5, seed=3)
    from pipelines.cli.from_config import config_from_args as build

    args = build_parser().parse_args(["train", "--size", "32x16", "--context", "3", "--warmup", "7", "--workers", "0",
                                      "-o", "runs/x", "--max-minutes", "2", "--bf16", "--lr-sparse", "0.001"])
    assert build(TrainConfig, args) == TrainConfig(image_size=(16, 32), num_context=3, warmup_steps=7, num_workers=0,
                                                   out_dir="runs/x", max_minutes=2.0, bf16=True, lr_sparse=0.001)
    args = build_parser().parse_args(["adapt", "s", "-o", "a.pt", "--params", "decoder", "--size", "32x32"])
    assert build(AdaptConfig, args, holdout=[1]) == AdaptConfig(params="decoder", size=(32, 32), holdout=[1])


@settings(max_examples=40, deadline=None)
@given(frames=st.integers(2, 100_000), crf=st.integers(0, 51), blend=st.floats(0, 100),
       transition=st.sampled_from(typing.get_args(Transition)), output_format=st.sampled_from(OUTPUT_FORMATS),
       K=st.none() | st.integers(1, 512), memory=st.floats(16, 2**20))
def test_any_valid_flags_round_trip(frames, crf, blend, transition, output_format, K, memory):
    argv = ["flythrough", "in", "-o", "x.mp4", f"--frames={frames}", f"--crf={crf}", f"--blend={blend!r}",
            f"--transition={transition}", f"--output-format={output_format}", f"--memory-budget={memory!r}"]
    argv += [f"--K={K}"] if K is not None else []
    cfg = config_from_args(build_parser().parse_args(argv))
    assert cfg == FlythroughConfig(frames=frames, crf=crf, blend=blend, transition=transition,
                                   output_format=output_format, K=K, memory_budget_mb=memory)


@pytest.mark.parametrize("argv, option", [
    (["flythrough", "in", "-o", "x.mp4", "--transition", "dissolve"], "--transition"),
    (["flythrough", "in", "-o", "x.mp4", "--output-format", "gif"], "--output-format"),
    (["flythrough", "in", "-o", "x.mp4", "--refine", "max"], "--refine"),
    (["flythrough", "in", "-o", "x.mp4", "--decoder-precision", "float16"], "--decoder-precision"),
    (["adapt", "s", "-o", "a.pt", "--params", "eyes"], "--params")])
def test_a_bad_choice_is_one_line_and_exit_2(capsys, argv, option):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and option in err and "invalid choice" in err


def test_configs_refuse_bad_choices_at_construction():
    with pytest.raises(FlythroughError, match="--transition"):
        FlythroughConfig(transition="dissolve")
    with pytest.raises(FlythroughError, match="--decoder-precision"):
        FlythroughConfig(decoder_precision="float16")
    from pointweave.errors import PointWeaveError

    with pytest.raises(PointWeaveError, match="unknown --params"):
        AdaptConfig(params="eyes")
    with pytest.raises(PointWeaveError, match="knn backend"):
        RenderPlan(K=20, trained_k=20, chunk=2048, k_min=None, k_radius=1.8, knn_backend="faiss", retrieval=True)


def test_the_fly_through_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        FlythroughConfig().frames = 3
    names = {f.name for f in dataclasses.fields(FlythroughConfig)}
    assert not names & {"on_frame", "ingest_options"}  # arguments of run_flythrough now
