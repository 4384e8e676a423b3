"""`pointweave bench`: a quick run on a procedural scene writes finite timings, metrics and plots;
``--budget-ms`` picks the most accurate setting within the budget, or says in one line that none fits."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pipelines.cli import main
from pipelines.evaluation.bench import PeakMemory, pareto_front, pick_within_budget
from pointweave.errors import PointWeaveError


def _setting(preset="cpu", size=128, budget="stride4", K=20, psnr=20.0, ms=100.0, untrained=False):
    return {"preset": preset, "size": size, "budget": budget, "K": K, "points": 2048.0, "points_kept": 1.0,
            "encode_ms": 50.0, "render_ms": ms, "render_ms_max": ms, "peak_mem_mb": 10.0,
            "psnr": None if untrained else psnr, "ssim": None if untrained else 0.5, "scenes": 1,
            "untrained": untrained, "pareto": False}


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    from synth.scenes import ProceduralConfig, write_scene

    path = tmp_path_factory.mktemp("bench") / "scene"
    write_scene(3, path, ProceduralConfig(size=(32, 32)), num_views=4)
    return path


def test_quick_bench_writes_json_table_and_plots(scene_dir, tmp_path, capsys):
    import cv2

    out = tmp_path / "bench"
    code = main(["bench", str(scene_dir), "-o", str(out), "--quick", "--sizes", "32", "--quiet",
                 "--budget-ms", "1e9"])
    assert code == 0
    result = json.loads((out / "bench.json").read_text())
    settings = result["settings"]
    assert len(settings) == 4 * 2  # quick: 4 budgets x K in {5, 20}, one preset, one size
    for s in settings:
        for key in ("encode_ms", "render_ms", "render_ms_max", "psnr", "ssim"):
            assert s[key] is not None and np.isfinite(s[key]), (key, s)
        assert s["points"] >= 1 and 0 < s["points_kept"] <= 1
        assert s["untrained"] is False  # the shipped cpu weights
    by = {(s["budget"], s["K"]): s for s in settings}
    assert by[("stride8", 20)]["points"] == by[("stride4", 20)]["points"] / 4
    assert by[("merge", 20)]["points"] <= by[("stride4", 20)]["points"]
    assert any(s["pareto"] for s in settings)
    assert {r["budget"] for r in result["k20_over_k5"]} == {"stride4", "stride8", "merge", "merge+conf"}
    growth = result["growth"]
    assert [r["points"] for r in growth["render_vs_points"]] == sorted(r["points"] for r in growth["render_vs_points"])
    assert all(np.isfinite(r["render_ms"]) for r in growth["render_vs_pixels"])
    assert [r["views"] for r in growth["encode_vs_views"]] == [2, 3]
    for name in ("pareto.png", "growth.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 100 and img.std() > 0
    printed = capsys.readouterr().out
    assert "K=20 / K=5 render time" in printed and "within 1e+09 ms" in printed
    # the output is refused a second time without --overwrite
    assert main(["bench", str(scene_dir), "-o", str(out), "--quick", "--sizes", "32", "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_budget_ms_picks_the_most_accurate_setting_that_fits(tmp_path, capsys):
    settings = [_setting(K=5, psnr=19.0, ms=40.0), _setting(K=10, psnr=20.5, ms=70.0),
                _setting(K=20, psnr=21.0, ms=120.0), _setting(size=256, K=20, psnr=22.0, ms=400.0),
                _setting(preset="paper", K=5, ms=10.0, untrained=True)]
    path = tmp_path / "bench.json"
    path.write_text(json.dumps({"settings": settings}))
    assert main(["bench", "--budget-ms", "100", "--from", str(path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert "K=10" in lines[0] and "20.50 dB" in lines[0]
    assert json.loads(lines[1])["setting"]["K"] == 10
    assert pick_within_budget({"settings": settings}, 1000)["size"] == 256
    assert pick_within_budget({"settings": settings}, 40)["K"] == 5  # the untrained 10 ms one is never picked
    # nothing fits: one line naming the fastest, exit 2
    assert main(["bench", "--budget-ms", "5", "--from", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no measured setting renders within 5 ms" in err and "40.0 ms" in err
    with pytest.raises(PointWeaveError, match="only untrained"):
        pick_within_budget({"settings": [_setting(untrained=True)]}, 100)


def test_bench_arguments_are_checked_in_one_line(tmp_path, capsys):
    (tmp_path / "bad.json").write_text("{}")
    assert main(["bench", "--budget-ms", "10", "--from", str(tmp_path / "bad.json")]) == 2
    assert "not a `pointweave bench` bench.json" in capsys.readouterr().err
    assert main(["bench", "--from", str(tmp_path / "bad.json")]) == 2
    assert "--budget-ms" in capsys.readouterr().err
    assert main(["bench", "-o", str(tmp_path / "o")]) == 2
    assert "at least one scene" in capsys.readouterr().err


def test_pareto_front_keeps_the_settings_no_faster_one_beats():
    s = [_setting(K=1, psnr=18.0, ms=10.0), _setting(K=2, psnr=17.0, ms=20.0), _setting(K=5, psnr=19.0, ms=30.0),
         _setting(K=20, psnr=19.0, ms=50.0), _setting(K=40, psnr=21.0, ms=90.0), _setting(K=3, untrained=True)]
    assert [x["K"] for x in pareto_front(s)] == [1, 5, 40]


def test_peak_memory_sees_a_large_temporary_allocation():
    with PeakMemory(torch.device("cpu")) as pm:
        x = torch.ones(64 * 2**20 // 4)  # 64 MiB, touched
        x.add_(1.0)
        import time

        time.sleep(0.02)
        del x
    if pm.mb is None:
        pytest.skip("no /proc/self/statm on this system")
    assert 48 <= pm.mb <= 256


def test_decoder_precision_is_a_bench_axis(scene_dir, tmp_path):
    out = tmp_path / "bench16"
    code = main(["bench", str(scene_dir), "-o", str(out), "--quick", "--sizes", "32", "--quiet", "--K", "5",
                 "--budgets", "stride4", "--decoder-precisions", "float32", "bfloat16"])
    assert code == 0
    result = json.loads((out / "bench.json").read_text())
    by = {s["precision"]: s for s in result["settings"]}
    assert set(by) == {"float32", "bfloat16"}
    for s in by.values():
        assert np.isfinite(s["render_ms"]) and np.isfinite(s["psnr"])
    # the same points and targets: only the decoder's rounding differs, so the scores stay close
    assert abs(by["bfloat16"]["psnr"] - by["float32"]["psnr"]) < 0.5
    assert by["bfloat16"]["points"] == by["float32"]["points"]
    with pytest.raises(SystemExit) as exc:  # argparse's one line: the choices
        main(["bench", str(scene_dir), "-o", str(tmp_path / "bad"), "--quick", "--decoder-precisions", "float16"])
    assert exc.value.code == 2
    assert not (tmp_path / "bad").exists()


def test_a_scene_too_small_for_a_triplet_fails_in_one_line(tmp_path, capsys):
    from synth.scenes import ProceduralConfig, write_scene

    small = tmp_path / "two"
    write_scene(5, small, ProceduralConfig(size=(32, 32)), num_views=2)
    out = tmp_path / "bench"
    assert main(["bench", str(small), "-o", str(out), "--quick", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2 views" in err[0] and "needs at least 3" in err[0] and "--gap" in err[0]
    assert not out.exists()
