"""The bad-input corpus: broken files of every kind a user can hand PointWeave, made by code.

``build_corpus(root)`` writes the files under ``root`` and returns the :class:`Case` list: the
CLI command to run on each and what must happen (exit code, the file named in a one-line
message). ``scripts/make_corpus.py`` writes the same corpus to ``tests/corpus/`` to look at.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image


class Payload:
    """Unpickling this would call ``print``: weights-only loading must refuse it."""

    def __reduce__(self):
        return (print, ("payload ran",))


@dataclass
class Case:
    name: str
    argv: list[str]          # pointweave arguments
    names: str               # a substring the one-line error must contain (the file)
    output: Path | None = None  # must not exist afterwards


def _jpeg(path: Path, size=(48, 64), seed=0) -> None:
    rng = np.random.default_rng(seed)
    Image.fromarray((rng.random((*size, 3)) * 255).astype(np.uint8)).save(path, quality=90)


def _scene_json(folder: Path, edit) -> Path:
    folder.mkdir(parents=True)
    (folder / "images").mkdir()
    views = []
    for i in range(3):
        _jpeg(folder / "images" / f"v{i}.jpg", seed=i)
        w2c = np.eye(4)
        w2c[0, 3] = -0.3 * i
        views.append({"name": f"v{i}", "image": f"images/v{i}.jpg", "width": 64, "height": 48,
                      "K": [[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]], "w2c": w2c.tolist(), "near": 0.5, "far": 9.0})
    data = {"schema": "pointweave.scene", "version": 1, "provenance": {}, "views": views}
    edit(data)
    (folder / "scene.json").write_text(json.dumps(data))  # NaN is written as the JSON extension token
    return folder


def build_corpus(root: Path, good_scene: Path, good_checkpoint: Path, good_ply: Path | None = None) -> list[Case]:
    """Write every broken input under ``root``; ``good_scene``/``good_checkpoint`` are valid ones
    the cases that break only one thing (a camera path, a checkpoint) run against."""
    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    out = root / "outputs"
    cases: list[Case] = []

    # ---------------------------------------------------------------- photo folders
    (root / "empty_folder").mkdir()
    cases.append(Case("empty folder", ["ingest", str(root / "empty_folder"), "-o", str(out / "s1")],
                      "empty_folder", out / "s1"))
    notes = root / "no_images"
    notes.mkdir()
    (notes / "readme.txt").write_text("not a photo")
    cases.append(Case("folder without images", ["ingest", str(notes), "-o", str(out / "s2")], "no_images",
                      out / "s2"))
    broken = root / "broken_photos"
    broken.mkdir()
    _jpeg(broken / "a.jpg")
    data = (broken / "a.jpg").read_bytes()
    (broken / "a.jpg").write_bytes(data[: len(data) // 3])    # truncated
    (broken / "b.jpg").write_bytes(b"")                        # zero bytes
    (broken / "c.jpg").write_text("I am text named .jpg")      # not an image
    cases.append(Case("only unreadable photos", ["ingest", str(broken), "-o", str(out / "s3")], "broken_photos",
                      out / "s3"))
    same = root / "identical_photos"
    same.mkdir()
    _jpeg(same / "p0.jpg")
    for i in range(1, 4):
        shutil.copy(same / "p0.jpg", same / f"p{i}.jpg")
    cases.append(Case("identical photos (SfM degenerate)", ["ingest", str(same), "-o", str(out / "s4")],
                      "identical_photos", out / "s4"))

    apart = root / "no_overlap_photos"
    apart.mkdir()
    for i in range(2):  # unrelated noise: SIFT finds features, nothing matches
        _jpeg(apart / f"q{i}.jpg", size=(240, 320), seed=100 + i)
    cases.append(Case("two photos with no overlap", ["ingest", str(apart), "-o", str(out / "s5")],
                      "no_overlap_photos", out / "s5"))

    # ---------------------------------------------------------------- scene.json
    def drop_key(d):
        del d["views"][1]["w2c"]

    def wrong_type(d):
        d["views"][0]["width"] = "sixty-four"

    def nan_pose(d):
        d["views"][2]["w2c"][1][3] = float("nan")

    def not_rotation(d):
        d["views"][1]["w2c"][0][0] = 3.0

    def negative_focal(d):
        d["views"][0]["K"][0][0] = -60.0

    for label, edit in (("missing key", drop_key), ("wrong type", wrong_type), ("NaN pose", nan_pose),
                        ("non-rotation", not_rotation), ("negative focal", negative_focal)):
        folder = _scene_json(root / f"scene_{label.replace(' ', '_').replace('-', '_')}", edit)
        cases.append(Case(f"scene.json {label}", ["flythrough", str(folder), "-o", str(out / f"{folder.name}.mp4"),
                                                  "--untrained", "--frames", "2"],
                          "scene.json", out / f"{folder.name}.mp4"))
    bad_json = root / "scene_bad_json"
    bad_json.mkdir()
    (bad_json / "scene.json").write_text("{\"schema\": \"pointweave.scene\", ")
    cases.append(Case("scene.json not JSON", ["flythrough", str(bad_json), "-o", str(out / "bj.mp4"), "--untrained"],
                      "scene.json", out / "bj.mp4"))

    # ---------------------------------------------------------------- dataset files
    tj = root / "transforms_malformed"
    tj.mkdir()
    (tj / "images").mkdir()
    _jpeg(tj / "images" / "0001.jpg")
    (tj / "transforms.json").write_text(json.dumps({"fl_x": 50, "frames": [{"file_path": "images/0001.jpg",
                                                                           "transform_matrix": [[1, 0], [0, 1]]}]}))
    cases.append(Case("transforms.json malformed", ["ingest", str(tj), "-o", str(out / "tj")], "transforms.json",
                      out / "tj"))
    llff = root / "llff_wrong_shape"
    (llff / "images").mkdir(parents=True)
    for i in range(3):
        _jpeg(llff / "images" / f"{i:03d}.jpg", seed=i)
    np.save(llff / "poses_bounds.npy", np.zeros((3, 12)))
    cases.append(Case("poses_bounds.npy wrong shape", ["ingest", str(llff), "-o", str(out / "llff")],
                      "poses_bounds.npy", out / "llff"))

    # ---------------------------------------------------------------- camera paths
    path_nan = root / "camera_path_nan.json"
    c2w = np.eye(4).flatten().tolist()
    c2w[3] = float("nan")
    path_nan.write_text(json.dumps({"render_height": 32, "render_width": 32,
                                    "camera_path": [{"camera_to_world": c2w, "fov": 50, "aspect": 1}] * 3}))
    path_bad = root / "camera_path_malformed.json"
    path_bad.write_text(json.dumps({"camera_path": [{"fov": 50}]}))
    for label, path in (("NaN", path_nan), ("malformed", path_bad)):
        cases.append(Case(f"camera_path.json {label}",
                          ["flythrough", str(good_scene), "-o", str(out / f"cp_{label}.mp4"), "--untrained",
                           "--trajectory", str(path)], path.name, out / f"cp_{label}.mp4"))

    # ---------------------------------------------------------------- checkpoints
    payload = torch.load(good_checkpoint, map_location="cpu", weights_only=True)
    wrong = dict(payload, preset="paper")
    torch.save(wrong, root / "wrong_preset.pt")
    data = Path(good_checkpoint).read_bytes()
    (root / "truncated.pt").write_bytes(data[: len(data) // 2])
    torch.save(dict(payload, extra=Payload()), root / "pickle_payload.pt")
    for name in ("wrong_preset.pt", "truncated.pt", "pickle_payload.pt"):
        cases.append(Case(f"checkpoint {name}", ["flythrough", str(good_scene), "-o", str(out / f"{name}.mp4"),
                                                 "--checkpoint", str(root / name), "--preset", "cpu"],
                          name, out / f"{name}.mp4"))

    # ---------------------------------------------------------------- PLY files
    ply_missing = root / "missing_properties.ply"
    ply_missing.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                           "property float z\nend_header\n0 0 1\n")
    ply_trunc = root / "truncated.ply"
    ply_trunc.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
                          b"property float y\nproperty float z\nend_header\n" + b"\x00" * 17)
    for path in (ply_missing, ply_trunc):
        cases.append(Case(f"PLY {path.stem}", ["render", "--points", str(path), "-o", str(out / f"{path.stem}.mp4")],
                          path.name, out / f"{path.stem}.mp4"))
    if good_ply is not None:
        cases += _ply_cases(root, Path(good_ply), out)
    return cases


def _ply_cases(root: Path, good_ply: Path, out: Path) -> list[Case]:
    """A real export with one property removed, and one with its vertex data cut short; their
    sidecars are re-signed so the check that fires is the one about the PLY itself."""
    import hashlib

    import open3d as o3d

    from pointweave.ply import sidecar_paths

    cases = []
    sidecar, companion = sidecar_paths(good_ply)

    def copy_with(name: str, write) -> Path:
        target = root / f"{name}.ply"
        write(target)
        side, comp = sidecar_paths(target)
        meta = json.loads(sidecar.read_text())
        meta["ply"]["file"] = target.name
        meta["ply"]["sha256"] = hashlib.sha256(target.read_bytes()).hexdigest()
        meta["companion"]["file"] = comp.name
        side.write_text(json.dumps(meta))
        shutil.copy(companion, comp)
        return target

    def drop_property(target: Path) -> None:
        cloud = o3d.t.io.read_point_cloud(str(good_ply))
        del cloud.point["b_3"]
        o3d.t.io.write_point_cloud(str(target), cloud)

    def cut_vertices(target: Path) -> None:
        data = good_ply.read_bytes()
        target.write_bytes(data[: len(data) * 2 // 3])

    for name, write in (("ply_without_b_3", drop_property), ("ply_cut_short", cut_vertices)):
        path = copy_with(name, write)
        cases.append(Case(f"PLY {name}", ["render", "--points", str(path), "-o", str(out / f"{name}.mp4")],
                          path.name, out / f"{name}.mp4"))
    return cases


def image_corpus(root: Path) -> list[Path]:
    """Odd but legal (or broken) image files for ``load_image``: each loads as float RGB or
    raises the project's ImageError."""
    root.mkdir(parents=True, exist_ok=True)
    rgb = (np.random.default_rng(0).random((8, 8, 3)) * 255).astype(np.uint8)
    files = {
        "one_pixel.png": lambda p: Image.fromarray(rgb[:1, :1]).save(p),
        "wide_20000x1.png": lambda p: Image.fromarray(np.zeros((1, 20000, 3), np.uint8)).save(p),
        "gray16.png": lambda p: Image.fromarray((np.arange(64).reshape(8, 8) * 1000).astype(np.uint16)).save(p),
        "palette.png": lambda p: Image.fromarray(rgb).convert("P").save(p),
        "cmyk.jpg": lambda p: Image.fromarray(rgb).convert("CMYK").save(p),
        "rgba.png": lambda p: Image.fromarray(np.dstack([rgb, np.full((8, 8), 128, np.uint8)])).save(p),
        "zero_bytes.png": lambda p: p.write_bytes(b""),
        "text.jpg": lambda p: p.write_text("hello"),
    }
    paths = []
    for name, make in files.items():
        make(root / name)
        paths.append(root / name)
    return paths
