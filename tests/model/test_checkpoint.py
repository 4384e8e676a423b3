"""Checkpoints load weights-only and refuse anything else with one clear line."""

from __future__ import annotations

import collections
import dataclasses

import pytest
import torch

from pointweave.checkpoint import dataclass_from_dict, load_checkpoint, save_checkpoint
from pointweave.errors import CheckpointError


class Payload:
    """A class torch's weights-only unpickler must refuse to instantiate."""

    def __reduce__(self):
        return (print, ("this would have run",))


@dataclasses.dataclass
class Inner:
    width: int = 8
    sizes: tuple[int, ...] = (1, 2)


@dataclasses.dataclass
class Outer:
    name: str = "cpu"
    inner: Inner = dataclasses.field(default_factory=Inner)


def _state():
    return collections.OrderedDict(w=torch.arange(6.0).reshape(2, 3), b=torch.zeros(2))


def test_round_trip_and_config(tmp_path):
    cfg = Outer("cpu", Inner(4, (3, 5)))
    path = save_checkpoint(tmp_path / "m.pt", _state(), "cpu", dataclasses.asdict(cfg), train={"step": 7})
    payload = load_checkpoint(path, expected_preset="cpu")
    assert torch.equal(payload["model"]["w"], _state()["w"])
    assert payload["train"]["step"] == 7
    assert dataclass_from_dict(Outer, payload["model_config"]) == cfg
    assert not list(tmp_path.glob(".*partial*"))
    with pytest.raises(TypeError):
        dataclass_from_dict(Outer, {"name": "x", "bogus": 1})


def test_wrong_preset_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", _state(), "cpu", {})
    with pytest.raises(CheckpointError, match=r"m.pt: checkpoint was trained for preset 'cpu', not 'paper'"):
        load_checkpoint(path, expected_preset="paper")


def test_truncated_and_foreign_files_are_refused(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", _state(), "cpu", {})
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cut.pt: truncated or corrupt"):
        load_checkpoint(tmp_path / "cut.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty.pt"):
        load_checkpoint(tmp_path / "empty.pt")
    torch.save({"state_dict": _state()}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="other.pt: not a PointWeave checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="absent.pt: checkpoint not found"):
        load_checkpoint(tmp_path / "absent.pt")


def test_pickle_payload_is_refused_not_run(tmp_path, capsys):
    torch.save({"format": "pointweave.checkpoint", "version": 1, "preset": "cpu", "model_config": {},
                "model": _state(), "evil": Payload()}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="evil.pt: refused") as err:
        load_checkpoint(tmp_path / "evil.pt")
    assert "\n" not in str(err.value)
    assert "this would have run" not in capsys.readouterr().out


def test_atomic_outputs_get_normal_permissions(tmp_path):
    import os

    from pointweave.atomic import atomic_dir, atomic_file

    mask = os.umask(0o022)
    try:
        with atomic_file(tmp_path / "f.txt") as tmp:
            tmp.write_text("x")
        with atomic_dir(tmp_path / "d") as tmp:
            (tmp / "a").write_text("y")
    finally:
        os.umask(mask)
    assert (tmp_path / "f.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755
    with pytest.raises(RuntimeError):
        with atomic_file(tmp_path / "g.txt") as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert not (tmp_path / "g.txt").exists() and not list(tmp_path.glob(".g*"))
