"""A scene too small for the job (issue 18): `train`, `eval`, `flythrough`, `export-ply` and `adapt`
fail at once with one line naming the folder, its views, what the job needs and the fix, exit 2 and
write nothing; `train` on a folder of Scenes skips the small ones with one warning line each."""

from __future__ import annotations

import argparse
import re
import shutil

import pytest

from pipelines.cli.entry import main
from synth.scenes import ProceduralConfig, write_scene

CFG = ProceduralConfig(size=(24, 32), num_context=2, num_target=2, supersample=1)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """``root/big`` (6 views) and ``root/tiny`` (3 views)."""
    root = tmp_path_factory.mktemp("view_counts") / "root"
    write_scene(3, root / "big", CFG, num_views=6)
    write_scene(5, root / "tiny", CFG, num_views=3)
    return root


def _run(capsys, *argv: str) -> tuple[int, list[str]]:
    code = main(list(argv))
    err = capsys.readouterr().err
    return code, [line for line in err.splitlines() if line.startswith("pointweave ")]


def _one_error(lines: list[str], folder, have: str, need: int, fix: str) -> str:
    errors = [line for line in lines if ": error: " in line]
    assert len(errors) == 1, lines
    line = errors[0]
    assert f"{folder}: {have}," in line and f"needs at least {need}" in line and fix in line, line
    return line


def test_train_on_a_scene_too_small_fails_before_writing(scenes, tmp_path, capsys):
    code, lines = _run(capsys, "train", "--scenes", str(scenes / "tiny"), "--context", "4", "--steps", "1",
                       "--size", "32x24", "-o", str(tmp_path / "run"))
    assert code == 2
    _one_error(lines, scenes / "tiny", "3 views", 5, "lower --context")
    assert not (tmp_path / "run").exists()


def test_train_on_a_folder_skips_small_scenes_with_one_warning_each(scenes, tmp_path, capsys):
    from pipelines.cli.train import _dataset

    args = argparse.Namespace(scenes=[str(scenes)], context=3, targets=1, pool=None)
    data = _dataset(args, (24, 32))
    lines = capsys.readouterr().err.splitlines()
    assert [s.root.name for s in data.scenes] == ["big"]
    assert len(lines) == 1 and re.search(r"warning: .*tiny: 3 views, fewer than the 4 .*; skipped$", lines[0])


def test_train_on_a_folder_without_a_scene_large_enough_fails_in_one_line(scenes, tmp_path, capsys):
    code, lines = _run(capsys, "train", "--scenes", str(scenes), "--context", "6", "--steps", "1",
                       "--size", "32x24", "-o", str(tmp_path / "run"))
    assert code == 2 and not (tmp_path / "run").exists()
    assert sum(": warning: " in line and "skipped" in line for line in lines) == 2
    errors = [line for line in lines if ": error: " in line]
    assert len(errors) == 1 and "no Scene with the 7 views" in errors[0] and "lower --context" in errors[0]


def test_real_scenes_skip_small_ones_with_a_warning(scenes, capsys):
    from pipelines.cli.train import _dataset

    args = argparse.Namespace(scenes=None, pool=None, context=2, targets=1, exposure_sigma=None,
                              real_scenes=[str(scenes)], real_fraction=0.5, real_gap=(2, 5), real_flip=0.5, seed=0)
    data = _dataset(args, (24, 32))
    lines = capsys.readouterr().err.splitlines()
    assert [s.root.name for s in data.real.scenes] == ["big"]
    assert sum("tiny: 3 views, fewer than the 4" in line and line.endswith("skipped") for line in lines) == 1


def test_eval_with_a_gap_wider_than_the_scene_fails_before_writing(scenes, tmp_path, capsys):
    code, lines = _run(capsys, "eval", str(scenes / "tiny"), "--gap", "4", "--untrained", "-o", str(tmp_path / "ev"))
    assert code == 2
    _one_error(lines, scenes / "tiny", "3 views", 5, "lower --gap")
    assert list(tmp_path.iterdir()) == []  # no output, no .ev.partial staging folder


def test_eval_interrupted_leaves_no_staging_folder(scenes, tmp_path, capsys, monkeypatch):
    import pipelines.evaluation.evaluate as evaluate

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "evaluate_scene", interrupted)
    code, lines = _run(capsys, "eval", str(scenes / "big"), "--untrained", "--size", "32x24", "-o",
                       str(tmp_path / "ev"))
    assert code == 130 and any("interrupted" in line for line in lines)
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".pointweave_scenes")] == []


@pytest.mark.parametrize("command, output", [("flythrough", "f.mp4"), ("export-ply", "p.ply"), ("view", "v")])
def test_context_larger_than_the_scene_fails_at_once(scenes, tmp_path, capsys, command, output):
    out = ["--output-dir" if command == "view" else "-o", str(tmp_path / output)]
    code, lines = _run(capsys, command, str(scenes / "tiny"), "--context", "5", "--untrained", *out)
    assert code == 2
    _one_error(lines, scenes / "tiny", "3 views", 5, "lower --context")
    assert list(tmp_path.iterdir()) == []


def test_context_larger_than_a_photo_folder_fails_before_sfm(synth_photo_folder, tmp_path, capsys):
    photos = tmp_path / "photos"
    photos.mkdir()
    for p in sorted(synth_photo_folder.iterdir())[:3]:
        shutil.copy(p, photos / p.name)
    code, lines = _run(capsys, "flythrough", str(photos), "--context", "4", "--untrained", "-o",
                       str(tmp_path / "f.mp4"))
    assert code == 2
    _one_error(lines, photos, "3 photos", 4, "ingest more photos")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]  # no f_scene/, no video


def test_adapt_with_too_few_views_outside_the_holdout(scenes, tmp_path, capsys):
    code, lines = _run(capsys, "adapt", str(scenes / "tiny"), "--holdout", "0", "--untrained", "-o",
                       str(tmp_path / "a.pt"))
    assert code == 2
    _one_error(lines, scenes / "tiny", "2 views", 3, "hold out fewer views")
    assert not (tmp_path / "a.pt").exists()
