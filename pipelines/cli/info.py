"""`pointweave info`: versions, devices and (with --preset) the model's parameter counts."""

from __future__ import annotations

import argparse
import importlib
import platform

HELP = "Show versions, devices and the model presets."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default=None, help="print parameter counts per part of this preset")


def _version(module: str) -> str:
    try:
        mod = importlib.import_module(module)
    except Exception as err:  # a broken optional dependency should not hide the others
        return f"unavailable ({type(err).__name__}: {err})"
    return getattr(mod, "__version__", "?")


def run(args: argparse.Namespace) -> int:
    import torch

    import pointweave

    print(f"pointweave {pointweave.__version__}")
    print(f"python     {platform.python_version()} ({platform.machine()})")
    for module in ("torch", "kornia", "pycolmap", "open3d", "cv2", "numpy", "imageio_ffmpeg"):
        print(f"{module:<10} {_version(module)}")
    cuda = torch.cuda.is_available()
    devices = ["cpu"] + ([f"cuda:{i} ({torch.cuda.get_device_name(i)})" for i in range(torch.cuda.device_count())]
                         if cuda else [])
    print(f"devices    {', '.join(devices)}")
    print(f"threads    {torch.get_num_threads()}")
    if args.preset is not None:
        from pointweave.model import describe_preset

        print(describe_preset(args.preset))
    return 0
