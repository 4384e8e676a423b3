"""Writing procedural views to disk: a pointweave Scene folder, or a plain folder of photos."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pointweave.atomic import atomic_dir
from pointweave.images import save_image
from pointweave.scene import Scene, View

from .sample import Sample
from .textures import KINDS

__all__ = ["usual_permissions", "write_photos", "write_sample_scene"]


def usual_permissions(folder: Path) -> None:
    """Give an atomic_dir temporary (mkdtemp: owner-only) the permissions a plain mkdir would."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(folder, 0o777 & ~umask)



def write_photos(images: np.ndarray, out_dir: str | os.PathLike, overwrite: bool = True) -> list[Path]:
    """``images`` ``(N, H, W, 3)`` in [0, 1] as ``photo_000.jpg`` ... in ``out_dir`` (written atomically,
    nothing else in it, as a user's photo folder would be); returns the photo paths."""
    out_dir = Path(out_dir)
    paths = []
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        usual_permissions(tmp)
        for i, img in enumerate(images):
            save_image(tmp / f"photo_{i:03d}.jpg", img, quality=92)
            paths.append(out_dir / f"photo_{i:03d}.jpg")
    return paths


def write_sample_scene(sample: Sample, seed: int, out_dir: str | os.PathLike, overwrite: bool = True) -> Scene:
    """``sample`` as a pointweave Scene folder ``out_dir`` (PNG images, ``.npy`` z-depth, GT cameras,
    per-view near/far; all views in capture order, the provenance records which were context)."""
    out_dir = Path(out_dir)
    H, W = sample.images.shape[-2:]
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        usual_permissions(tmp)
        (tmp / "images").mkdir()
        (tmp / "depths").mkdir()
        views = []
        for i in range(sample.images.shape[0]):
            name = f"view_{i:03d}"
            save_image(tmp / "images" / f"{name}.png", sample.images[i].permute(1, 2, 0).numpy())
            np.save(tmp / "depths" / f"{name}.npy", sample.depth[i].numpy())
            views.append(View(name, f"images/{name}.png", W, H, sample.K[i].double().numpy(),
                              sample.w2c[i].numpy(), float(sample.near[i]), float(sample.far[i]),
                              f"depths/{name}.npy"))
        scene = Scene(tmp, views, {"importer": "procedural", "seed": int(seed), "regime": sample.regime,
                                   "context": sample.context_idx, "targets": sample.target_idx,
                                   "kinds": list(KINDS)})
        scene.save(tmp)
    return Scene.load(out_dir)
