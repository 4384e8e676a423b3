"""Small, complete dataset folders of every importer's format, stray files and broken look-alikes,
written on the fly for the detection tests (nothing large is committed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

W, H, F = 32, 24, 30.0  # image size and focal of every fixture camera

DATASETS = ("photos", "colmap", "transforms_json", "llff", "middlebury", "dtu", "re10k")


def image(path: Path, seed: int, size: tuple[int, int] = (W, H)) -> Path:
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path)
    return path


def poses(n: int) -> list[np.ndarray]:
    """``n`` OpenCV w2c ``(4, 4)`` looking at the origin from 4 units."""
    out = []
    for i in range(n):
        R = Rotation.from_euler("y", 10.0 * (i - n / 2), degrees=True).as_matrix()
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R, [0.0, 0.0, 4.0]
        out.append(w2c)
    return out


def _K() -> np.ndarray:
    return np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])


def write_photos(root: Path, n: int = 3, sub: str = "images") -> list[Path]:
    return [image(root / sub / f"p{i}.jpg", i) for i in range(n)]


def write_colmap(root: Path, n: int = 3) -> None:
    model = root / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    (model / "cameras.txt").write_text(f"1 PINHOLE {W} {H} {F} {F} {W / 2} {H / 2}\n")
    lines = []
    for i, w2c in enumerate(poses(n), start=1):
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        t = w2c[:3, 3]
        lines += [f"{i} {qw} {qx} {qy} {qz} {t[0]} {t[1]} {t[2]} 1 v{i}.png", ""]
        image(root / "images" / f"v{i}.png", 100 + i)
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    (model / "points3D.txt").write_text("")


def write_transforms(root: Path, n: int = 3) -> None:
    frames = []
    for i, w2c in enumerate(poses(n)):
        c2w = np.linalg.inv(w2c) @ np.diag([1.0, -1.0, -1.0, 1.0])
        frames.append({"file_path": f"./train/r_{i}.png", "transform_matrix": c2w.tolist()})
        image(root / "train" / f"r_{i}.png", 200 + i)
    (root / "transforms.json").write_text(json.dumps({"camera_angle_x": 2 * np.arctan(W / 2 / F), "frames": frames}))


def write_llff(root: Path, n: int = 3) -> None:
    rows = []
    for i, w2c in enumerate(poses(n)):
        c2w_gl = np.linalg.inv(w2c) @ np.diag([1.0, -1.0, -1.0, 1.0])
        llff = np.column_stack([-c2w_gl[:3, 1], c2w_gl[:3, 0], c2w_gl[:3, 2], c2w_gl[:3, 3], [H, W, F]])
        rows.append(np.concatenate([llff.ravel(), [2.0, 6.0]]))
        image(root / "images" / f"IMG_{i:04d}.JPG", 300 + i)
    np.save(root / "poses_bounds.npy", np.array(rows))


def write_middlebury(root: Path, n: int = 3) -> None:
    lines = [str(n)]
    for i, w2c in enumerate(poses(n)):
        name = f"temple{i:04d}.png"
        image(root / name, 400 + i)
        lines.append(" ".join([name, *(f"{v:.9g}" for v in _K().ravel()), *(f"{v:.9g}" for v in w2c[:3, :3].ravel()),
                               *(f"{v:.9g}" for v in w2c[:3, 3])]))
    (root / "temple_par.txt").write_text("\n".join(lines) + "\n")


def write_dtu(root: Path, n: int = 3) -> None:
    arrays = {}
    for i, w2c in enumerate(poses(n)):
        P = np.eye(4)
        P[:3] = _K() @ w2c[:3]
        arrays[f"world_mat_{i}"] = P
        arrays[f"scale_mat_{i}"] = np.diag([2.0, 2.0, 2.0, 1.0])
        image(root / "image" / f"{i:06d}.png", 500 + i)
    np.savez(root / "cameras.npz", **arrays)


def _jpeg_tensor(seed: int) -> torch.Tensor:
    import io

    buf = io.BytesIO()
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(buf, format="JPEG")
    return torch.frombuffer(bytearray(buf.getvalue()), dtype=torch.uint8)


def write_re10k(root: Path, n: int = 3) -> None:
    root.mkdir(parents=True, exist_ok=True)
    cams = [[F / W, F / H, 0.5, 0.5, 0.0, 0.0, *w2c[:3].ravel()] for w2c in poses(n)]
    example = {"url": "https://example.invalid/x", "timestamps": torch.arange(n, dtype=torch.int64) * 1000,
               "cameras": torch.tensor(cams, dtype=torch.float32), "images": [_jpeg_tensor(600 + i) for i in range(n)],
               "key": "scene0"}
    torch.save([example], root / "000000.torch")
    (root / "index.json").write_text(json.dumps({"scene0": "000000.torch"}))


WRITERS = {"photos": write_photos, "colmap": write_colmap, "transforms_json": write_transforms, "llff": write_llff,
           "middlebury": write_middlebury, "dtu": write_dtu, "re10k": write_re10k}

# Files whose names are another format's evidence, relative to the dataset root.
LOOKALIKES = ("transforms.json", "transforms_train.json", "poses_bounds.npy", "stray_par.txt", "cameras.npz",
              "cameras_sphere.npz", "000001.torch", "index.json", "database.db", "cameras.txt", "images.txt",
              "sparse/cameras.bin", "sparse/images.bin", "sparse/1/cameras.txt", "sparse/1/images.txt",
              "scene.json")
# Names with no meaning to any importer.
STRAYS = ("notes.txt", "meta.json", "calib.json", "extra.npy", "README.md", "points.ply", "misc/data.json",
          "misc/a.npy", "eval/index.json", "thumbs.db", ".DS_Store")


def corrupt_bytes(kind: int, seed: int) -> bytes:
    """Broken content: empty, random bytes, JSON of the wrong shape, or a truncated real file."""
    rng = np.random.default_rng(seed)
    choices = [b"", rng.integers(0, 256, 64, dtype=np.uint8).tobytes(), b"{}", b"[1, 2, 3]", b'{"frames": 3}',
               b'{"frames": [{"file_path": 7}]}', b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, "
               b"'shape': (99999999, 17), }", b"PK\x03\x04broken", b"3\nx.png 1 2 3\n", b"\x80\x02garbage",
               b"SQLite format 3\x00" + bytes(84), b"not a number\n" * 3]
    return choices[kind % len(choices)]


def write_file(root: Path, rel: str, data: bytes) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_dir():
        return
    path.write_bytes(data)
