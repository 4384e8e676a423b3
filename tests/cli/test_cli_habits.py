"""One CLI, one set of habits (issue #31): every command that prints progress accepts --quiet, every
command that prints a report accepts --json (one JSON object on stdout, nothing else there), and an option
that several commands share has the same nargs, kind of value and dest everywhere."""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import pytest

from pipelines.cli import COMMANDS, build_parser, main

# What each command prints, from reading its run(): progress (tqdm bars, say(...) lines on stderr) and a
# report (a table, a summary, a result line or object on stdout).
PRINTS_PROGRESS = {"ingest", "flythrough", "view", "export-ply", "export-splat", "export-dataset", "render",
                   "train", "eval", "adapt", "bench"}
PRINTS_REPORT = {"info", "ingest", "flythrough", "export-ply", "export-splat", "export-dataset", "render", "eval",
                 "adapt", "bench"}
# commands without --quiet: each prints no progress at all
NO_QUIET = {"info": "versions and devices only: a report (so --json), no progress"}
# commands without --json: each prints no report
NO_JSON = {"view": "a long-running server: progress lines and the URL, no report to print at the end",
           "train": "logs go to the run folder (CSV, TensorBoard); stdout gets no report"}
# (option, command): an option string some commands share but this one spells with a different dest/nargs/kind
EXCEPTIONS = {
    ("--K", "bench"): "a sweep: several K values (nargs '+', dest Ks), not the one K of the render commands",
    ("-o", "view"): "-o/--output-dir, the folder saved camera paths go to (default out/view); pipelines/cli/view.py "
                    "is owned by the viewer work",
}


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


SUB = _subparsers()


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s: a for a in parser._actions if not isinstance(a, argparse._HelpAction) for s in a.option_strings}


def _kind(action: argparse.Action) -> str:
    if action.choices is not None:
        return "choices"
    if action.nargs == 0:
        return type(action).__name__
    t = action.type
    return getattr(getattr(t, "kind", None), "__name__", None) or getattr(t, "__name__", None) or "str"


def test_the_lists_name_every_command():
    assert set(SUB) == set(COMMANDS)
    assert PRINTS_PROGRESS | PRINTS_REPORT == set(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_progress_means_quiet_and_report_means_json(command):
    options = _options(SUB[command])
    if command in NO_QUIET:
        assert command not in PRINTS_PROGRESS, f"{command} prints progress: give it --quiet"
        assert "--json" in options, f"{command}: {NO_QUIET[command]}, so it must take --json"
    if command in PRINTS_PROGRESS:
        assert "--quiet" in options, f"{command} prints progress but refuses --quiet"
    if command in PRINTS_REPORT:
        assert "--json" in options, f"{command} prints a report but refuses --json"
    elif command not in NO_JSON:
        pytest.fail(f"{command}: no report and not in NO_JSON; say why it has no --json")
    for flag in ("--quiet", "--json"):
        if flag in options:
            action = options[flag]
            assert action.nargs == 0 and action.const is True and action.default is False, (command, flag)


def test_shared_options_mean_the_same_everywhere():
    seen: dict[str, dict[tuple, list[str]]] = defaultdict(lambda: defaultdict(list))
    for command, parser in SUB.items():
        for option, action in _options(parser).items():
            if (option, command) in EXCEPTIONS:
                continue
            seen[option][(action.dest, action.nargs, _kind(action))].append(command)
    shared = {o: v for o, v in seen.items() if sum(len(c) for c in v.values()) > 1}
    assert {"-o", "--output", "--out", "--overwrite", "--quiet", "--json", "--seed", "--device"} <= set(shared)
    clashes = {o: dict(v) for o, v in shared.items() if len(v) > 1}
    assert not clashes, f"same option, different dest/nargs/kind: {clashes}"


def test_exceptions_are_still_needed():
    for option, command in EXCEPTIONS:
        assert option in _options(SUB[command]), f"{command} {option}: gone, drop the exception"


def test_output_spellings_are_one_option():
    for command in ("eval", "adapt", "bench", "train", "ingest", "flythrough", "export-ply", "export-splat",
                    "export-dataset", "render"):
        options = _options(SUB[command])
        assert options["-o"] is options["--output"] is options["--out"], command
        assert options["-o"].dest == "output"
    helps = {_options(SUB[c])["--overwrite"].help for c in SUB if "--overwrite" in _options(SUB[c])}
    assert len(helps) == 1


def test_info_json_is_one_object(capsys):
    assert main(["info", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert isinstance(report, dict) and "cpu" in report["devices"] and "torch" in report["modules"]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    from synth.scenes import ProceduralConfig, write_scene

    root = tmp_path_factory.mktemp("habits")
    write_scene(7, root / "scene", ProceduralConfig(size=(48, 48), regime_weights={"orbit": 1.0}, supersample=1),
                num_views=5)
    return root / "scene"


def test_eval_quiet_json_prints_one_object_and_no_bar(scene_dir, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["eval", str(scene_dir), "--untrained", "--quiet", "--json", "--max-entries", "1", "--size", "32x32",
                 "--methods", "model", "--grids", "0", "--refine", "off", "--agreement", "off", "-o", str(out)]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)  # exactly one JSON object: anything else on stdout fails to parse
    assert report["output"] == str(out) and "model" in report["methods"] and report["meta"]["untrained"] is True
    assert "it/s" not in captured.err and "entry/s" not in captured.err and "\r" not in captured.err
    assert (out / "summary.json").is_file()
    # the old spelling still works and --quiet's bar patch was undone
    from tqdm import tqdm

    assert tqdm(range(1), disable=False).disable is False
    assert main(["eval", str(scene_dir), "--untrained", "--quiet", "--max-entries", "1", "--size", "32x32",
                 "--methods", "model", "--grids", "0", "--refine", "off", "--agreement", "off",
                 "--out", str(tmp_path / "again")]) == 0
    assert "PSNR" in capsys.readouterr().out
