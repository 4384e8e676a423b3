"""Evaluation: index makers, aggregation order, and an end-to-end run with the baselines."""

from __future__ import annotations

import json

import pytest
import torch

from pipelines.evaluation.evaluate import load_index, photo_set_index, summarize
from pointweave.errors import PointWeaveError


class _Scene:
    def __init__(self, n):
        self.views = [type("V", (), {"name": f"v{i}"})() for i in range(n)]
        self.path = "scene.json"

    def index_of(self, name):
        return [v.name for v in self.views].index(name)


def test_photo_set_index_neighbour_triplets():
    index = photo_set_index(_Scene(6), gap=2)
    assert list(index.values())[0] == {"context": [0, 2], "target": [1]}
    assert len(index) == 4
    ring = photo_set_index(_Scene(6), gap=3, wrap=True)
    assert ring["0005"] == {"context": [5, 2], "target": [0, 1]}
    assert len(photo_set_index(_Scene(20), gap=2, step=5, max_entries=3)) == 3
    with pytest.raises(PointWeaveError):
        photo_set_index(_Scene(2), gap=2)
    with pytest.raises(PointWeaveError):
        photo_set_index(_Scene(6), gap=1)


def test_load_index_resolves_names_skips_null_and_rejects_bad_entries(tmp_path):
    path = tmp_path / "index.json"
    path.write_text(json.dumps({"a": {"context": ["v0", 3], "target": ["v1", 2]}, "b": None}))
    assert load_index(path, _Scene(4)) == {"a": {"context": [0, 3], "target": [1, 2]}}
    path.write_text(json.dumps({"a": {"context": [0], "target": [1]}}))
    with pytest.raises(PointWeaveError, match="index.json: entry 'a' needs >= 2 context"):
        load_index(path, _Scene(4))
    path.write_text(json.dumps({"a": {"context": [0, 9], "target": [1]}}))
    with pytest.raises(PointWeaveError, match="invalid view 9"):
        load_index(path, _Scene(4))


def test_summary_averages_targets_then_entries_then_scenes():
    rows = []
    # scene s1: entry e1 has targets 10 and 20 (mean 15), entry e2 has 30 -> scene mean 22.5
    for entry, values in (("e1", [10, 20]), ("e2", [30])):
        rows += [{"scene": "s1", "entry": entry, "target": "t", "method": "m", "psnr": v, "ssim": 0.5,
                  "lpips": None} for v in values]
    rows.append({"scene": "s2", "entry": "e1", "target": "t", "method": "m", "psnr": 40.0, "ssim": 1.0,
                 "lpips": None})
    out = summarize(rows)["m"]
    assert out["scenes"]["s1"]["psnr"] == pytest.approx(22.5)
    assert out["psnr"] == pytest.approx((22.5 + 40.0) / 2)
    assert out["lpips"] is None and out["scenes"]["s1"]["entries"] == 2


@pytest.mark.slow
def test_eval_command_end_to_end_on_a_procedural_scene(tmp_path, capsys):
    from pipelines.cli import main
    from pipelines.evaluation.metrics import psnr
    from pointweave.scene import Scene
    from pointweave.views import prepare_views
    from synth.scenes import ProceduralConfig, write_scene

    write_scene(3, tmp_path / "scene", ProceduralConfig(size=(32, 32)), num_views=4)
    out = tmp_path / "eval"
    code = main(["eval", str(tmp_path / "scene"), "-o", str(out), "--untrained", "--size", "32x32",
                 "--max-entries", "2", "--grids", "1", "--point-budget", "stride8", "--k-min", "5"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    methods = summary["methods"]
    assert set(methods) == {"model", "no_retrieval", "nearest", "splat"}
    assert summary["meta"]["lpips"] in ("available", "unavailable")
    # what was rendered with is on record
    assert summary["meta"]["K"] == 20 and summary["meta"]["k_min"] == 5
    assert summary["meta"]["point_budget"]["grid_step"] == 2
    assert all(m["psnr"] is not None and m["psnr"] > 0 for m in methods.values())
    assert len(list((out / "grids").glob("*.png"))) == 1
    assert (out / "per_scene.csv").read_text().count("\n") == 1 + 4
    # the nearest-view score in the CSV is the metric on the same images, entry by entry
    import csv

    from pipelines.evaluation.baselines import nearest_view

    scene = Scene.load(tmp_path / "scene")
    ctx, tgt, _ = prepare_views(scene, [0, 2], [1], size=(32, 32))
    expected = float(psnr(nearest_view(ctx.cameras, ctx.images, tgt.cameras)[0][0, 0], tgt.images[0, 0]))
    with (out / "per_target.csv").open() as fh:
        row = next(r for r in csv.DictReader(fh) if r["method"] == "nearest" and r["entry"] == "0000")
    assert float(row["psnr"]) == pytest.approx(expected, abs=1e-4)
    assert torch.isfinite(torch.tensor(methods["model"]["psnr"]))
    assert main(["eval", str(tmp_path / "scene"), "-o", str(out), "--untrained", "--size", "32x32"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_no_retrieval_render_ignores_the_context_images():
    from pointweave.cameras import Cameras
    from pointweave.model import PointWeave
    from pointweave.views import Views

    torch.manual_seed(0)
    model = PointWeave("cpu").eval()
    K = torch.tensor([[32.0, 0, 16], [0, 32.0, 16], [0, 0, 1]])
    w2c = torch.eye(4).repeat(1, 2, 1, 1)
    w2c[0, 1, 0, 3] = -0.5
    cams = Cameras(K.expand(1, 2, 3, 3), w2c, 32, 32)
    views = Views(torch.rand(1, 2, 3, 32, 32), cams, torch.full((1, 2), 0.5), torch.full((1, 2), 10.0))
    target = Cameras(K.expand(1, 1, 3, 3), torch.eye(4).expand(1, 1, 4, 4), 32, 32)
    with torch.no_grad():
        points = model.encode(views)
        full = model.render(points, target)
        off = model.render(points, target, retrieval=False)
        # swapping the retrieval source images changes the full render but not the ablation
        points.images = torch.rand_like(points.images)
        full2 = model.render(points, target)
        off2 = model.render(points, target, retrieval=False)
    assert torch.count_nonzero(off.context) == 0
    assert torch.equal(off.image, off2.image)
    assert not torch.equal(full.image, full2.image)
