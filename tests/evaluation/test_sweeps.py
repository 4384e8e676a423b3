"""Consistency sweeps (pipelines/evaluation/sweeps.py) and the chart helper (pipelines/evaluation/plots.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import shared_set
from hypothesis import given
from hypothesis import strategies as st

from pipelines.evaluation.evaluate import EvalConfig, evaluate_scene, photo_set_index
from pipelines.evaluation.plots import line_plot, log_ticks, nice_ticks, scatter_plot
from pipelines.evaluation.sweeps import (
    Setting,
    SweepConfig,
    SweepGrid,
    masked_scores,
    scale_scene,
    summarize_sweep,
    sweep_sets,
    transform_camera,
    warp_to_camera,
    write_sweep_outputs,
)
from pointweave.cameras import look_at_w2c
from pointweave.images import save_image
from pointweave.model import PointWeave
from pointweave.model.synthetic import smooth_images
from pointweave.scene import Scene, View
from pointweave.views import prepare_views


def _K(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _images(n: int, H: int, W: int, seed: int = 0) -> torch.Tensor:
    return smooth_images(n, H, W, torch.Generator().manual_seed(seed))


def _toy_scene(root: Path, n: int = 3, size: int = 64) -> Scene:
    """A few look-at cameras on a short arc with smooth random images, written as a Scene folder."""
    images = _images(n, size, size, seed=7)
    views = []
    for i in range(n):
        center = torch.tensor([0.3 * (i - (n - 1) / 2), 0.02 * i, 0.0])
        w2c = look_at_w2c(center, torch.tensor([0.0, 0.0, 2.0])).numpy()
        name = f"v{i}"
        save_image(root / "images" / f"{name}.png", images[i].permute(1, 2, 0).numpy())
        views.append(View(name, f"images/{name}.png", size, size, _K(60.0, 60.0, size / 2, size / 2).numpy(),
                          w2c, near=0.5, far=6.0))
    scene = Scene(root, views, {"importer": "test"})
    scene.save(root)
    return Scene.load(root)


# ------------------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("setting", [Setting("roll", 0.0), Setting("fov", 1.0), Setting("anisotropy", 1.0),
                                     Setting("roll", 360.0)])
def test_identity_settings_warp_to_the_image_with_every_pixel_valid(setting):
    images = _images(2, 24, 40)
    K = _K(35.0, 33.0, 18.3, 13.1).expand(2, 3, 3)
    w2c = look_at_w2c(torch.tensor([0.1, 0.2, -1.0]), torch.zeros(3)).expand(2, 4, 4)
    K_new, w2c_new, H = transform_camera(K, w2c, setting)
    assert torch.allclose(K_new, K) and torch.allclose(w2c_new, w2c, atol=1e-12)
    assert torch.allclose(H, torch.eye(3, dtype=torch.float64).expand(2, 3, 3), atol=1e-12)
    warped, mask = warp_to_camera(images, H)
    assert mask.shape == (2, 24, 40) and bool(mask.all())
    assert (warped - images).abs().max() < 1e-4


def test_roll_180_is_a_flip_of_both_image_axes():
    images = _images(3, 20, 30, seed=1)
    K = _K(28.0, 25.0, 15.0, 10.0).expand(3, 3, 3)  # principal point at the image centre
    _, w2c_new, H = transform_camera(K, torch.eye(4, dtype=torch.float64).expand(3, 4, 4), Setting("roll", 180.0))
    assert torch.allclose(w2c_new[0, :3, :3], torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)),
                          atol=1e-12)
    warped, mask = warp_to_camera(images, H)
    assert bool(mask.all())
    assert (warped - images.flip(-1, -2)).abs().max() < 1e-4


def _plane_render(K: torch.Tensor, w2c: torch.Tensor, H: int, W: int, plane_w2c: torch.Tensor,
                  depth: float) -> torch.Tensor:
    """Ray-cast ``(3, H, W)`` of a textured plane ``z = depth`` in the frame of ``plane_w2c``.

    The texture is a smooth, non-symmetric function of the plane's own (x, y), so a wrong roll
    sign, focal direction or pixel-centre convention shows up as a large difference.
    """
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5, torch.arange(W, dtype=torch.float64) + 0.5,
                          indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1)  # (H, W, 3)
    R, t = w2c[:3, :3], w2c[:3, 3]
    dirs = pix @ torch.linalg.inv(K).T @ R  # world directions R^T K^-1 p, one per row
    center = -R.T @ t
    Rp, tp = plane_w2c[:3, :3], plane_w2c[:3, 3]
    o = Rp @ center + tp  # ray origin and directions in the plane's frame
    d = dirs @ Rp.T
    lam = (depth - o[2]) / d[..., 2]
    x = o[0] + lam * d[..., 0]
    y = o[1] + lam * d[..., 1]
    r = 0.5 + 0.25 * torch.sin(1.7 * x + 0.6 * y + 0.4)
    g = 0.5 + 0.25 * torch.cos(1.1 * y - 0.5 * x * x + 0.2)
    b = 0.5 + 0.2 * torch.sin(2.3 * x * y + 1.0)
    return torch.stack([r, g, b]).float()


@pytest.mark.parametrize("setting", [Setting("roll", 30.0), Setting("roll", 90.0), Setting("fov", 0.6),
                                     Setting("fov", 1.6), Setting("anisotropy", 0.5), Setting("anisotropy", 1.8)])
def test_warped_gt_equals_the_reprojected_plane(setting):
    """Model-free check of the geometry: warping the GT of a fronto-parallel textured plane by the
    induced homography gives what a ray caster sees from the transformed camera."""
    H, W = 40, 56
    K = _K(48.0, 44.0, 26.7, 21.2)
    w2c = look_at_w2c(torch.tensor([0.4, -0.3, -2.0]), torch.tensor([0.0, 0.1, 1.0]))
    gt = _plane_render(K, w2c, H, W, w2c, depth=2.5)
    K_new, w2c_new, Hom = transform_camera(K, w2c, setting)
    truth = _plane_render(K_new, w2c_new, H, W, w2c, depth=2.5)
    warped, mask = warp_to_camera(gt, Hom)
    assert mask.float().mean() > 0.2
    err = (warped - truth).abs().amax(0)[mask]
    assert err.max() < 3e-3, float(err.max())  # a half-pixel slip in the convention gives > 6e-3
    # the check has teeth: the opposite roll / the inverse intrinsics change is far off
    inverse = Setting(setting.axis, -setting.value if setting.axis == "roll" else 1 / setting.value)
    warped_wrong, mask_wrong = warp_to_camera(gt, transform_camera(K, w2c, inverse)[2])
    both = mask & mask_wrong
    assert (warped_wrong - truth).abs().amax(0)[both].mean() > 0.03


_axis_values = st.one_of(
    st.tuples(st.just("roll"), st.floats(0.0, 360.0)),
    st.tuples(st.just("fov"), st.floats(0.3, 3.0)),
    st.tuples(st.just("anisotropy"), st.floats(0.25, 4.0)),
)


@given(axis_value=_axis_values, fx=st.floats(15.0, 60.0), aspect=st.floats(0.7, 1.4),
       cx=st.floats(0.3, 0.7), cy=st.floats(0.3, 0.7))
def test_mask_is_false_outside_the_warped_footprint(axis_value, fx, aspect, cx, cy):
    """Two-sided: a valid pixel's centre maps back inside the GT (within bilinear reach), and a pixel
    whose 3x3 neighbourhood maps back well inside is valid."""
    Hh, Ww = 18, 26
    K = _K(fx, fx * aspect, cx * Ww, cy * Hh)
    _, _, Hom = transform_camera(K, torch.eye(4, dtype=torch.float64), Setting(*axis_value))
    _, mask = warp_to_camera(torch.rand(3, Hh, Ww), Hom)
    v, u = torch.meshgrid(torch.arange(Hh, dtype=torch.float64) + 0.5, torch.arange(Ww, dtype=torch.float64) + 0.5,
                          indexing="ij")
    pre = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(Hom).T
    pre = pre[..., :2] / pre[..., 2:]  # GT position of each new pixel centre (continuous coordinates)
    lo = torch.tensor([0.5, 0.5], dtype=torch.float64)
    hi = torch.tensor([Ww - 0.5, Hh - 0.5], dtype=torch.float64)  # first and last GT pixel centres
    reach = ((pre >= lo - 2e-3) & (pre <= hi + 2e-3)).all(-1)
    assert not bool((mask & ~reach).any()), "a valid pixel samples outside the GT"
    # the one-pixel erosion: every in-image neighbour of a valid pixel is within reach too
    reach_pad = torch.nn.functional.pad((~reach).double()[None, None], (1, 1, 1, 1), value=0.0)
    near_outside = torch.nn.functional.max_pool2d(reach_pad, 3, stride=1)[0, 0] > 0.5
    assert not bool((mask & near_outside).any()), "a valid pixel borders one outside the GT (no erosion)"
    inside = ((pre > lo + 1e-2) & (pre < hi - 1e-2)).all(-1).double()
    # every in-image neighbour inside too (the border counts as inside, like the erosion's padding)
    padded = torch.nn.functional.pad(inside[None, None], (1, 1, 1, 1), value=1.0)
    all_inside = -torch.nn.functional.max_pool2d(-padded, 3, stride=1)[0, 0] > 0.5
    assert bool(mask[all_inside].all()), "a pixel well inside the footprint is marked invalid"


# ------------------------------------------------------------------------------------- world scale
def _check_scale_invariance(scene: Scene, context: list[int], targets: list[int], size: tuple[int, int]) -> None:
    ctx1, tgt1, _ = prepare_views(scene, context, targets, size=size, normalize=True)
    raw1, raw_t1, _ = prepare_views(scene, context, targets, size=size, normalize=False, load_target_images=False)
    for s in (0.1, 10.0):
        scaled = scale_scene(scene, s)
        ctx, tgt, _ = prepare_views(scaled, context, targets, size=size, normalize=True, load_target_images=False)
        for a, b in ((ctx, ctx1), (tgt, tgt1)):
            assert (a.cameras.w2c - b.cameras.w2c).abs().max() <= 1e-5
            assert torch.equal(a.cameras.K, b.cameras.K)
            assert torch.allclose(a.near, b.near, rtol=1e-5) and torch.allclose(a.far, b.far, rtol=1e-5)
        raw, raw_t, _ = prepare_views(scaled, context, targets, size=size, normalize=False, load_target_images=False)
        # without normalization the methods see the scaled world: translations and bounds × s
        assert torch.allclose(raw.cameras.w2c[..., :3, 3], raw1.cameras.w2c[..., :3, 3] * s, rtol=1e-5, atol=1e-6)
        assert torch.allclose(raw.cameras.w2c[..., :3, :3], raw1.cameras.w2c[..., :3, :3])
        assert (raw.cameras.w2c - raw1.cameras.w2c).abs().max() > 1e-2
        assert torch.allclose(raw.near, raw1.near * s, rtol=1e-5)


def test_world_scale_leaves_normalized_cameras_invariant_and_changes_raw_ones(tmp_path):
    scene = _toy_scene(tmp_path / "scene", n=3, size=32)
    _check_scale_invariance(scene, [0, 2], [1], (32, 32))


@pytest.mark.shared_data
def test_world_scale_invariance_on_real_middlebury_cameras(tmp_path):
    from pipelines.cli.scenes import scene_for

    scene = scene_for(shared_set("middlebury_templeRing"), tmp_path / "cache")
    _check_scale_invariance(scene, [10, 12], [11], (64, 64))


# ------------------------------------------------------------------------------------- scoring
def test_masked_scores_ignore_pixels_outside_the_mask():
    gt = _images(1, 32, 32, seed=3)
    pred = gt.clone()
    pred[..., :, :8] = 1 - pred[..., :, :8]  # wrong only where the mask is False
    mask = torch.ones(1, 32, 32, dtype=torch.bool)
    mask[..., :8] = False
    p, s = masked_scores(pred, gt, mask)
    assert math.isinf(float(p[0])) and float(s[0]) == pytest.approx(1.0)
    p_all, _ = masked_scores(pred, gt, torch.ones_like(mask))
    assert float(p_all[0]) < 20


# ------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def untrained() -> PointWeave:
    torch.manual_seed(0)
    return PointWeave("cpu").eval()


def test_tiny_sweep_writes_json_csv_png_and_roll0_matches_evaluate(tmp_path, untrained):
    scene = _toy_scene(tmp_path / "scene", n=3, size=64)
    index = photo_set_index(scene, gap=2, max_entries=1)
    cfg = SweepConfig(size=(64, 64), grid=SweepGrid(roll_deg=(0.0, 45.0), focal_scale=(), anisotropy=(),
                                                    world_scale=()))
    out = tmp_path / "out"
    with torch.inference_mode():
        rows = sweep_sets(untrained, [("toy", scene, index)], cfg, progress=False, example_dir=out / "examples")
        reference = evaluate_scene(untrained, scene, index, EvalConfig(size=(64, 64), methods=("model", "nearest",
                                                                                              "splat")), "toy")
    assert len(rows) == 2 * 3  # 2 settings x 3 methods x 1 target
    summary = summarize_sweep(rows)
    paths = write_sweep_outputs(out, rows, summary, {"test": True})
    for key in ("json", "csv", "per_target", "table", "psnr_toy", "psnr_mean", "ssim_mean"):
        assert paths[key].is_file() and paths[key].stat().st_size > 0, key
    png = cv2.imread(str(paths["psnr_mean"]))
    assert png is not None and png.shape[0] > 100 and png.std() > 5  # a drawn chart, not a blank
    assert (out / "examples" / "toy_0000_roll.png").is_file()
    data = json.loads(paths["json"].read_text())
    roll = data["sets"]["toy"]["roll"]
    assert roll["values"] == [0.0, 45.0]
    for key in ("0", "45"):
        for method in ("model", "nearest", "splat"):
            m = roll["settings"][key][method]
            assert math.isfinite(m["psnr"]) and -1 <= m["ssim"] <= 1 and 0 < m["valid_fraction"] <= 1
    assert roll["settings"]["0"]["model"]["valid_fraction"] == 1.0
    assert roll["settings"]["45"]["model"]["valid_fraction"] < 0.9  # corners of the rotated GT
    assert roll["mean"]["model"]["psnr"] == pytest.approx(
        (roll["settings"]["0"]["model"]["psnr"] + roll["settings"]["45"]["model"]["psnr"]) / 2)
    # roll 0 is the plain evaluation: the same numbers as evaluate_scene
    for method in ("model", "nearest", "splat"):
        ref = next(r for r in reference if r["method"] == method)
        assert roll["settings"]["0"][method]["psnr"] == pytest.approx(ref["psnr"], abs=1e-4)
        assert roll["settings"]["0"][method]["ssim"] == pytest.approx(ref["ssim"], abs=1e-5)
    csv_text = paths["csv"].read_text()
    assert "toy,roll,45,model" in csv_text and "mean,roll,mean,model" in csv_text


def test_normalized_world_scale_gives_the_same_scores_and_raw_scale_is_reported(tmp_path, untrained):
    scene = _toy_scene(tmp_path / "scene", n=3, size=32)
    index = photo_set_index(scene, gap=2, max_entries=1)
    cfg = SweepConfig(size=(32, 32), methods=("model", "nearest"),
                      grid=SweepGrid(roll_deg=(), focal_scale=(), anisotropy=(), world_scale=(0.1, 10.0)))
    with torch.inference_mode():
        rows = sweep_sets(untrained, [("toy", scene, index)], cfg, progress=False)
    summary = summarize_sweep(rows)["sets"]["toy"]
    assert set(summary) == {"scale", "scale_unnormalized"}
    norm = summary["scale"]["settings"]
    assert norm["0.1"]["model"]["psnr"] == pytest.approx(norm["10"]["model"]["psnr"], abs=1e-3)
    assert norm["0.1"]["nearest"]["psnr"] == pytest.approx(norm["10"]["nearest"]["psnr"], abs=1e-6)
    raw = summary["scale_unnormalized"]["settings"]
    assert all(math.isfinite(raw[k]["model"]["psnr"]) and raw[k]["model"]["valid_fraction"] == 1.0
               for k in ("0.1", "10"))


def test_setting_rejects_unknown_axes_and_non_positive_factors():
    with pytest.raises(ValueError):
        Setting("zoom", 1.0)
    with pytest.raises(ValueError):
        Setting("fov", 0.0)
    grid = SweepGrid()
    axes = [s.axis for s in grid.settings()]
    assert axes.count("roll") == 5 and axes.count("scale") == 5 and axes.count("scale_unnormalized") == 5


# ------------------------------------------------------------------------------------- plots
def test_plots_write_pngs_and_skip_non_finite_points(tmp_path):
    line = line_plot(tmp_path / "line.png", {"a": ([0.1, 1, 10], [1.0, float("nan"), 3.0]), "b": ([0.1, 10], [2, 2])},
                     "t", "x", "y", log_x=True)
    scatter = scatter_plot(tmp_path / "scatter.png", {"p": ([1, 2, 3], [3, 1, 2])}, "pareto", "ms", "PSNR",
                           labels={"p": ["K=5", "K=10", "K=20"]})
    for path in (line, scatter):
        img = cv2.imread(str(path))
        assert img is not None and img.shape == (380, 560, 3) and img.std() > 5
    assert nice_ticks(0, 180) == [0, 50, 100, 150] and nice_ticks(20.1, 24.9)[0] >= 20.1
    assert log_ticks(0.5, 2.0) == [0.5, 1.0, 2.0]
    assert np.allclose(log_ticks(1e-4, 1e4), [1e-4, 1e-2, 1, 1e2, 1e4])


@pytest.mark.filterwarnings("ignore:UNTRAINED MODEL")
def test_consistency_script_runs_on_a_scene_folder(tmp_path, capsys):
    import importlib.util

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "consistency_sweep.py"
    spec = importlib.util.spec_from_file_location("consistency_sweep", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    scene_dir = tmp_path / "toy"
    _toy_scene(scene_dir, n=3, size=32)
    out = tmp_path / "sweep"
    rc = module.main(["--sets", str(scene_dir), "--size", "32", "--triplets", "1", "-o", str(out), "--untrained",
                      "--axes", "roll", "scale_unnormalized", "--roll", "0,30", "--scale", "2", "--examples", "0"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "roll" in printed and "scale (no norm)" in printed
    data = json.loads((out / "consistency.json").read_text())
    assert list(data["sets"]["toy"]) == ["roll", "scale_unnormalized"]
    assert data["meta"]["model"]["trained"] is False and data["meta"]["grid"]["roll_deg"] == [0.0, 30.0]
    assert (out / "psnr_toy.png").is_file() and not (out / "examples").exists()
