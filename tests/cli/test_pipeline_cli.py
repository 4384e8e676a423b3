"""The flythrough / export-ply / render commands and load_model: weights sources, one-line errors."""

from __future__ import annotations

import warnings

import pytest
import torch

import pointweave.pretrained as pretrained
from pipelines.cli import build_parser, main
from pointweave.checkpoint import save_checkpoint
from pointweave.errors import CheckpointError, PointWeaveError
from pointweave.presets import get_preset


@pytest.fixture
def no_shipped_weights(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path / "weights")
    monkeypatch.setattr(pretrained, "_warned_untrained", False)
    return tmp_path / "weights"


def test_no_weights_is_a_clear_error(no_shipped_weights):
    with pytest.raises(PointWeaveError) as err:
        pretrained.load_model("cpu")
    text = str(err.value)
    assert "--checkpoint" in text and "--untrained" in text and "cpu.pt" in text and "\n" not in text


def test_untrained_weights_are_seeded_and_warn_once(no_shipped_weights):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a, info = pretrained.load_model("cpu", allow_untrained=True, seed=3)
        b, _ = pretrained.load_model("cpu", allow_untrained=True, seed=3)
        c, _ = pretrained.load_model("cpu", allow_untrained=True, seed=4)
    assert sum("UNTRAINED" in str(w.message) for w in caught) == 1
    assert info.trained is False and info.checkpoint is None and not a.training
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    pretrained.load_model("cpu", allow_untrained=True, seed=3)
    assert torch.equal(torch.rand(1), before)  # the caller's random stream is left alone


def test_checkpoint_loads_exactly_and_is_shipped_by_default(no_shipped_weights, tmp_path):
    src, _ = pretrained.load_model("cpu", allow_untrained=True, seed=9)
    cfg = get_preset("cpu")
    ckpt = save_checkpoint(tmp_path / "m.pt", src.state_dict(), "cpu", cfg.to_dict())
    model, info = pretrained.load_model(checkpoint=ckpt)
    assert info.trained and info.preset == "cpu" and info.checkpoint == str(ckpt)
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in src.state_dict().items())
    with pytest.raises(CheckpointError, match="preset"):
        pretrained.load_model("paper", checkpoint=ckpt)
    no_shipped_weights.mkdir()
    (no_shipped_weights / "cpu.pt").write_bytes(ckpt.read_bytes())
    shipped, info = pretrained.load_model("cpu")
    assert info.trained and info.checkpoint.endswith("cpu.pt")


def test_checkpoint_with_wrong_weights_is_refused(tmp_path):
    cfg = get_preset("cpu")
    ckpt = save_checkpoint(tmp_path / "bad.pt", {"nope": torch.zeros(1)}, "cpu", cfg.to_dict())
    with pytest.raises(CheckpointError) as err:
        pretrained.load_model(checkpoint=ckpt)
    assert "bad.pt" in str(err.value) and "\n" not in str(err.value)


def test_help_lists_the_new_commands(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    out = capsys.readouterr().out
    for name in ("flythrough", "export-ply", "render"):
        assert name in out


def run_cli(argv, capsys) -> tuple[int, str]:
    rc = main(argv)
    return rc, capsys.readouterr().err.strip()


def test_missing_input_one_line(tmp_path, capsys):
    rc, err = run_cli(["flythrough", str(tmp_path / "nothing"), "-o", str(tmp_path / "o.mp4"), "--untrained",
                       "--quiet"], capsys)
    assert rc == 2 and "no such file" in err and len(err.splitlines()) == 1


def test_bad_size_is_an_argument_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["flythrough", str(tmp_path), "-o", str(tmp_path / "o.mp4"), "--size", "big"])
    assert exit_.value.code == 2 and "WIDTHxHEIGHT" in capsys.readouterr().err


def test_unknown_device(tmp_path, capsys):
    (tmp_path / "photos").mkdir()
    rc, err = run_cli(["export-ply", str(tmp_path / "photos"), "-o", str(tmp_path / "p.ply"), "--untrained",
                       "--device", "tpu9"], capsys)
    assert rc == 2 and "device" in err and len(err.splitlines()) == 1


def test_export_ply_needs_ply_suffix(tmp_path, capsys):
    rc, err = run_cli(["export-ply", str(tmp_path), "-o", str(tmp_path / "p.xyz"), "--untrained"], capsys)
    assert rc == 2 and ".ply" in err


def test_render_missing_points(tmp_path, capsys):
    rc, err = run_cli(["render", "--points", str(tmp_path / "none.ply"), "-o", str(tmp_path / "o.mp4"),
                       "--untrained"], capsys)
    assert rc == 2 and "none.ply" in err and len(err.splitlines()) == 1


def test_render_of_untrained_points_needs_the_flag(tmp_path, capsys):
    from pipelines.render.config import FlythroughConfig, FlythroughError
    from pipelines.render.inputs import model_for_points
    from pointweave.normalize import Similarity
    from pointweave.ply import PlyError, PlyInfo

    info = PlyInfo("cpu", 32, 8, "world", Similarity.identity(), extra={"model": {"trained": False}, "seed": 5})
    with pytest.raises(FlythroughError, match="--untrained"):
        model_for_points(info, FlythroughConfig())
    model, model_info = model_for_points(info, FlythroughConfig(untrained=True))
    reference, _ = pretrained.load_model("cpu", allow_untrained=True, seed=5)
    assert all(torch.equal(v, reference.state_dict()[k]) for k, v in model.state_dict().items())
    mismatch = PlyInfo("cpu", 16, 8, "world", Similarity.identity(), extra={"model": {"trained": False}})
    with pytest.raises(PlyError, match="C=16"):
        model_for_points(mismatch, FlythroughConfig(untrained=True))
    with pytest.raises(PlyError, match="preset"):
        model_for_points(info, FlythroughConfig(untrained=True, preset="paper"))
