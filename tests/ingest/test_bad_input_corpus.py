"""Every input of the bad-input corpus: non-zero exit, one line naming the file, nothing left behind."""

from __future__ import annotations

import pytest
import torch
from badinput_corpus import build_corpus, image_corpus

from pointweave.errors import ImageError
from pointweave.images import load_image


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    from pointweave.checkpoint import save_checkpoint
    from pointweave.model import PointWeave
    from synth.scenes import ProceduralConfig, write_scene

    root = tmp_path_factory.mktemp("corpus")
    good_scene = root / "good_scene"
    write_scene(5, good_scene, ProceduralConfig(size=(32, 32)), num_views=4)
    torch.manual_seed(0)
    model = PointWeave("cpu")
    good_ckpt = save_checkpoint(root / "good.pt", model.state_dict(), "cpu", model.cfg.to_dict())
    from pipelines.cli import main

    assert main(["export-ply", str(good_scene), "-o", str(root / "good.ply"), "--untrained"]) == 0
    return build_corpus(root / "bad", good_scene, good_ckpt, root / "good.ply")


def _case_ids():
    # names only, for readable test ids; the real cases are built in the fixture
    return ["empty folder", "folder without images", "only unreadable photos", "identical photos (SfM degenerate)",
            "two photos with no overlap", "PLY ply_without_b_3", "PLY ply_cut_short",
            "scene.json missing key", "scene.json wrong type", "scene.json NaN pose", "scene.json non-rotation",
            "scene.json negative focal", "scene.json not JSON", "transforms.json malformed",
            "poses_bounds.npy wrong shape", "camera_path.json NaN", "camera_path.json malformed",
            "checkpoint wrong_preset.pt", "checkpoint truncated.pt", "checkpoint pickle_payload.pt",
            "PLY missing_properties", "PLY truncated"]


@pytest.mark.parametrize("name", _case_ids())
def test_bad_input_gives_one_clear_line(corpus, name, capsys):
    from pipelines.cli import main

    case = next(c for c in corpus if c.name == name)
    code = main(case.argv)
    captured = capsys.readouterr()
    errors = [line for line in captured.err.splitlines() if ": error: " in line]
    assert code != 0, f"{name}: exit code 0"
    assert "Traceback" not in captured.err
    assert len(errors) == 1, f"{name}: expected one error line, got:\n{captured.err}"
    assert case.names in errors[0], f"{name}: error does not name {case.names!r}: {errors[0]}"
    assert "payload ran" not in captured.out
    if case.output is not None:
        assert not case.output.exists(), f"{name}: left {case.output} behind"
        leftovers = list(case.output.parent.glob(f".{case.output.stem}*")) if case.output.parent.exists() else []
        assert not leftovers, f"{name}: left temporary files {leftovers}"


def test_corpus_covers_every_case(corpus):
    assert sorted(c.name for c in corpus) == sorted(_case_ids())


def test_odd_images_load_as_rgb_or_fail_cleanly(tmp_path):
    loaded, refused = 0, 0
    for path in image_corpus(tmp_path):
        try:
            image = load_image(path)
        except ImageError as err:
            assert path.name in str(err) and "\n" not in str(err)
            refused += 1
            continue
        assert image.ndim == 3 and image.shape[2] == 3 and image.dtype.name == "float32"
        assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0
        loaded += 1
    assert (loaded, refused) == (6, 2)
