"""`pointweave info`: versions, devices and (with --preset) the model's parameter counts."""

from __future__ import annotations

import argparse
import importlib
import json
import platform

HELP = "Show versions, devices and the model presets."

MODULES = ("torch", "kornia", "pycolmap", "open3d", "cv2", "numpy", "imageio_ffmpeg")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipelines.cli.model_args import add_json_argument

    parser.add_argument("--preset", default=None, help="print parameter counts per part of this preset")
    add_json_argument(parser, "versions, devices, threads and the --preset description")


def _version(module: str) -> str:
    try:
        mod = importlib.import_module(module)
    except Exception as err:  # a broken optional dependency should not hide the others
        return f"unavailable ({type(err).__name__}: {err})"
    return getattr(mod, "__version__", "?")


def run(args: argparse.Namespace) -> int:
    import torch

    import pointweave

    cuda = torch.cuda.is_available()
    devices = ["cpu"] + ([f"cuda:{i} ({torch.cuda.get_device_name(i)})" for i in range(torch.cuda.device_count())]
                         if cuda else [])
    versions = {module: _version(module) for module in MODULES}
    preset = None
    if args.preset is not None:
        from pointweave.model import describe_preset

        preset = describe_preset(args.preset)
    if getattr(args, "json", False):
        print(json.dumps({"pointweave": pointweave.__version__, "python": platform.python_version(),
                          "machine": platform.machine(), "modules": versions, "devices": devices,
                          "threads": torch.get_num_threads(),
                          **({"preset": {"name": args.preset, "description": preset}} if preset is not None
                             else {})}))
        return 0
    print(f"pointweave {pointweave.__version__}")
    print(f"python     {platform.python_version()} ({platform.machine()})")
    for module, version in versions.items():
        print(f"{module:<10} {version}")
    print(f"devices    {', '.join(devices)}")
    print(f"threads    {torch.get_num_threads()}")
    if preset is not None:
        print(preset)
    return 0
