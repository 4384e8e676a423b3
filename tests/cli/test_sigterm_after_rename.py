"""An interrupt that lands after a one-output job has renamed its output into place (while it prints its
report): exit 0 and the output kept, not "interrupted" with a complete output left behind."""

from __future__ import annotations

import argparse

import pytest

from pipelines.cli import entry
from pointweave.atomic import atomic_dir, atomic_file, was_committed


def test_committed_outputs_are_recorded_and_failed_ones_are_not(tmp_path):
    with atomic_dir(tmp_path / "scene") as tmp:
        (tmp / "scene.json").write_text("{}")
    assert was_committed(tmp_path / "scene") and was_committed(tmp_path / "x" / ".." / "scene")
    with pytest.raises(KeyboardInterrupt), atomic_file(tmp_path / "a.txt") as tmp:
        tmp.write_text("half")
        raise KeyboardInterrupt
    assert not was_committed(tmp_path / "a.txt") and not (tmp_path / "a.txt").exists()


def _job(tmp_path, command: str, commit: bool):
    out = tmp_path / f"{command}_{commit}"

    def run(args):
        if commit:
            with atomic_dir(out) as tmp:
                (tmp / "scene.json").write_text("{}")
        raise KeyboardInterrupt  # the SIGTERM handler's exception, after (or before) the rename

    return argparse.Namespace(command=command, output=str(out), _run=run), out


def test_late_interrupt_of_a_one_output_command_keeps_its_complete_output(tmp_path, capsys):
    args, out = _job(tmp_path, "ingest", commit=True)
    assert entry._dispatch(args) == 0 and out.is_dir()
    assert "interrupted after" in capsys.readouterr().err


@pytest.mark.parametrize(("command", "commit"), [("ingest", False), ("flythrough", True)])
def test_other_interrupts_still_exit_130(tmp_path, capsys, command, commit):
    args, _ = _job(tmp_path, command, commit)
    assert entry._dispatch(args) == 130
    assert "interrupted" in capsys.readouterr().err


def test_an_interrupted_multi_output_job_names_the_outputs_it_completed(tmp_path, capsys):
    video, sheet = tmp_path / "fly.mp4", tmp_path / "fly_sheet.png"

    def run(args):
        with atomic_file(video) as tmp:
            tmp.write_bytes(b"video")
        with atomic_file(sheet) as tmp:  # interrupted while the second output is written
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt

    args = argparse.Namespace(command="flythrough", output=str(video), _run=run)
    assert entry._dispatch(args) == 130
    err = capsys.readouterr().err
    assert str(video.resolve()) in err and "fly_sheet" not in err and "kept" in err
    assert video.read_bytes() == b"video" and not sheet.exists()


def test_outputs_from_an_earlier_job_in_the_process_are_not_named(tmp_path, capsys):
    with atomic_file(tmp_path / "earlier.ply") as tmp:
        tmp.write_bytes(b"ply")
    args, _ = _job(tmp_path, "export-ply", commit=False)
    assert entry._dispatch(args) == 130
    err = capsys.readouterr().err
    assert "earlier.ply" not in err and "partial outputs were removed" in err


def test_an_earlier_ingest_of_the_same_folder_does_not_make_an_interrupted_one_succeed(tmp_path, capsys):
    args, out = _job(tmp_path, "ingest", commit=True)
    assert entry._dispatch(args) == 0  # the first ingest completed its Scene
    capsys.readouterr()

    def interrupted(_args):  # the same output again (--overwrite), interrupted before its rename
        raise KeyboardInterrupt

    again = argparse.Namespace(command="ingest", output=str(out), _run=interrupted)
    assert entry._dispatch(again) == 130
    assert "interrupted; partial outputs were removed" in capsys.readouterr().err
