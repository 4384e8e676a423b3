"""Per-scene adaptation: which parameters move, the step/time budget, and the written checkpoint."""

from __future__ import annotations

import json

import pytest
import torch

from pointweave.errors import PointWeaveError


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    from synth.scenes import ProceduralConfig, write_scene

    root = tmp_path_factory.mktemp("adapt") / "scene"
    write_scene(11, root, ProceduralConfig(size=(32, 32)), num_views=5)
    return root


def test_renderer_adaptation_freezes_the_backbone_and_moves_the_decoder(scene_dir):
    from pipelines.training.adapt import AdaptConfig, adapt
    from pointweave.model import PointWeave
    from pointweave.scene import Scene

    torch.manual_seed(0)
    model = PointWeave("cpu")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    log = adapt(model, Scene.load(scene_dir), AdaptConfig(seconds=600, params="renderer", size=(32, 32),
                                                          max_steps=2, holdout=[2]), progress=False)
    assert [row["step"] for row in log] == [1, 2]
    after = model.state_dict()
    backbone = [k for k in before if k.startswith("backbone.") and before[k].is_floating_point()]
    decoder = [k for k in before if k.startswith("decoder.") and before[k].is_floating_point()]
    assert all(torch.equal(before[k], after[k]) for k in backbone)
    assert any(not torch.equal(before[k], after[k]) for k in decoder)
    assert all(p.requires_grad for p in model.parameters())  # frozen flags are restored


def test_too_few_views_outside_the_holdout_is_refused(scene_dir):
    from pipelines.training.adapt import AdaptConfig, adapt
    from pointweave.model import PointWeave
    from pointweave.scene import Scene

    with pytest.raises(PointWeaveError, match="at least 3 views outside"):
        adapt(PointWeave("cpu"), Scene.load(scene_dir), AdaptConfig(holdout=[0, 1, 2], max_steps=1), progress=False)
    with pytest.raises(PointWeaveError, match="unknown --params"):
        adapt(PointWeave("cpu"), Scene.load(scene_dir), AdaptConfig(params="eyes", max_steps=1), progress=False)


def test_adapt_command_writes_a_loadable_checkpoint(scene_dir, tmp_path, capsys):
    from pipelines.cli import main
    from pointweave.checkpoint import load_checkpoint
    from pointweave.pretrained import DEFAULT_PRESET, load_model

    out = tmp_path / "adapted.pt"
    assert main(["adapt", str(scene_dir), "-o", str(out), "--untrained", "--size", "32x32", "--max-steps", "1",
                 "--holdout", "4"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["steps"] == 1 and report["holdout"] == [4] and report["base_trained"] is False
    payload = load_checkpoint(out)
    assert payload["provenance"]["adapted_on"].endswith("scene")
    model, info = load_model(checkpoint=out)
    assert info.trained and info.preset == DEFAULT_PRESET
    assert main(["adapt", str(scene_dir), "-o", str(out), "--untrained", "--max-steps", "1"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_flythrough_adapts_before_encoding_when_asked(scene_dir, tmp_path):
    from pipelines.cli import main

    out = tmp_path / "fly.mp4"
    assert main(["flythrough", str(scene_dir), "-o", str(out), "--untrained", "--frames", "3", "--size", "32x32",
                 "--adapt-seconds", "1", "--quiet"]) == 0
    timings = json.loads((tmp_path / "fly_timings.json").read_text())
    assert timings["stages_s"]["adapt"] > 0
