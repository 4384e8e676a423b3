"""scripts/grow_preset.py: a deeper-decoder model grown from cpu weights renders exactly what they render."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from pointweave.checkpoint import save_checkpoint
from pointweave.errors import PointWeaveError
from pointweave.model import PointWeave
from pointweave.model.synthetic import toy_views
from pointweave.presets import get_preset

_SCRIPT = Path(__file__).parents[2] / "scripts" / "grow_preset.py"
_SPEC = importlib.util.spec_from_file_location("grow_preset", _SCRIPT)
grow_preset = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(grow_preset)


def _trained_looking_cpu(path):
    torch.manual_seed(3)
    model = PointWeave(get_preset("cpu"))
    with torch.no_grad():  # residual scales that are not zero, as after training
        for name, p in model.named_parameters():
            if name.endswith((".beta", ".gamma")):
                p.normal_(0, 0.5)
    save_checkpoint(path, model.state_dict(), "cpu", get_preset("cpu").to_dict())
    return model


def test_grown_model_renders_the_same_and_has_more_decoder(tmp_path):
    source = _trained_looking_cpu(tmp_path / "cpu.pt").eval()
    grown, cfg, new = grow_preset.grow(tmp_path / "cpu.pt", "cpu-deep")
    grown.eval()
    assert cfg.name == "cpu-deep" and new and all(".decoder." in f".{k}" or k.startswith("decoder") for k in new)
    assert sum(p.numel() for p in grown.parameters()) > sum(p.numel() for p in source.parameters())
    ctx, tgt = toy_views(height=32, width=32, targets=1, seed=1)
    with torch.no_grad():
        a = source.render(source.encode(ctx), tgt[:, 0]).image
        b = grown.render(grown.encode(ctx), tgt[:, 0]).image
    assert torch.allclose(a, b, atol=1e-5)
    assert a.abs().max() > 0


def test_growing_into_a_shallower_preset_is_one_line(tmp_path):
    _trained_looking_cpu(tmp_path / "cpu.pt")
    with pytest.raises(PointWeaveError, match="grow only into a preset with the widths of .cpu."):
        grow_preset.grow(tmp_path / "cpu.pt", "paper")
