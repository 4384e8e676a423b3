"""`pointweave train`: train a preset on procedural data, a sample pool or Scene folders.

The same command runs single-process or under ``torchrun`` (DistributedDataParallel, gloo on
CPU, nccl on GPU), e.g. ``torchrun --nproc_per_node 2 -m pipelines.cli train ...``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
import torch.distributed as dist

HELP = "Train a PointWeave preset (procedural data, a sample pool, or Scene folders); resumable, DDP-ready."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipelines.cli.model_args import add_config_arguments, add_quiet_argument, number_in
    from pipelines.training.train import TrainConfig

    add_config_arguments(parser, TrainConfig, [
        "preset", "out_dir", "steps", "max_minutes", "batch_size", "image_size", "num_context", "num_targets",
        "lr_renderer", "lr_backbone", "lr_sparse", "warmup_steps", "grad_clip", "bf16", "perceptual_weight",
        "depth_weight", "point_depth_weight", "gradient_weight"])
    # the model and the data, not the recipe: read by run() and _dataset(), never stored in TrainConfig
    parser.add_argument("--validity-ramp", type=number_in(float, 0, 0.5), default=None, metavar="FRACTION",
                        help="train a model whose retrieval validity ramps over this fraction of a context "
                             "image's shorter side (default: the preset's, 0 = the paper's hard mask)")
    add_config_arguments(parser, TrainConfig, ["vgg16_weights"])
    parser.add_argument("--exposure-sigma", type=number_in(float, 0, 5), default=None,
                        help="procedural data: log-gain std of the exposure drift between views (default: the "
                             "generator's 0.15; lower = less unpredictable target brightness)")
    parser.add_argument("--pool", default=None, help="train on a pre-generated sample pool folder")
    parser.add_argument("--scenes", nargs="*", default=None,
                        help="train on these Scene folders (or folders of Scene folders; those with fewer than "
                             "--context + 1 views are skipped with a warning) instead")
    parser.add_argument("--real-scenes", nargs="+", default=None, metavar="DIR",
                        help="mix real posed Scenes into the procedural data: Scene folders, or folders of Scene "
                             "folders (those with >= 4 views); views are put in a spatial order, items get a "
                             "consistent photometric jitter and a horizontal flip (pipelines.training.data_mix)")
    parser.add_argument("--real-fraction", type=number_in(float, 0, 1), default=0.5,
                        help="with --real-scenes: probability that an item is real (default: %(default)s)")
    parser.add_argument("--real-gap", type=number_in(int, 1, 1000), nargs=2, default=(2, 5), metavar=("MIN", "MAX"),
                        help="with --real-scenes: context views span this many steps of the view order")
    parser.add_argument("--real-flip", type=number_in(float, 0, 1), default=0.5,
                        help="with --real-scenes: flip probability")
    parser.add_argument("--sparse-drop", type=number_in(float, 0, 1), default=0.3,
                        help="a preset with sparse_depth_input (cpu-sparse): share of items shown no SfM points "
                             "(default: %(default)s; procedural items get points simulated from their depth)")
    parser.add_argument("--sparse-keep-min", type=number_in(float, 0, 1), default=0.2,
                        help="a preset with sparse_depth_input: otherwise each point is kept with a probability "
                             "drawn from [this, 1] (default: %(default)s)")
    add_config_arguments(parser, TrainConfig, ["num_workers", "checkpoint_every", "validate_every", "log_every"])
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    add_config_arguments(parser, TrainConfig, ["init_checkpoint", "seed"])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                        help="cpu, cuda or cuda:N (default: cuda when available, else cpu)")
    add_quiet_argument(parser)


def _procedural_dataset(args, size):
    import dataclasses

    from pipelines.training.data import PoolDataset, ProceduralDataset
    from synth.scenes import ProceduralConfig

    if args.pool:
        return PoolDataset(args.pool)
    cfg = ProceduralConfig(size=size, num_context=args.context, num_target=args.targets)
    if getattr(args, "exposure_sigma", None) is not None:
        cfg.photometric = dataclasses.replace(cfg.photometric, exposure_sigma=args.exposure_sigma)
    return ProceduralDataset(cfg)


def _dataset(args, size):
    from pipelines.cli.scenes import INGEST_MORE, scenes_with_views
    from pipelines.training.data import SceneDataset

    # an item is --context views and a target between them (SceneDataset's rule)
    job = f"train --context {args.context} ({args.context} context views and a target)"
    fix = f"lower --context {INGEST_MORE}"
    if args.scenes:
        dirs = scenes_with_views(args.scenes, args.context + 1, job, fix, "train")
        return SceneDataset(dirs, size=size, num_context=args.context, num_target=args.targets)
    procedural = _procedural_dataset(args, size)
    if getattr(args, "real_scenes", None):
        from pipelines.training.data_mix import MixedDataset, real_scene_dataset

        # inside a folder, Scenes under 4 views are passed over: too few for the gaps of real_scene_dataset
        real_job = (f"train --real-scenes --context {args.context} (inside a folder 4, else {args.context} "
                    "context views and a target)")
        dirs = scenes_with_views(args.real_scenes, args.context + 1, real_job, fix, "train", min_views=4)
        real = real_scene_dataset(dirs, size=size, num_context=args.context, num_target=args.targets,
                                  gap=tuple(getattr(args, "real_gap", (2, 5))), seed=getattr(args, "seed", 0),
                                  flip_probability=getattr(args, "real_flip", 0.5))
        print(f"pointweave train: real Scenes ({len(dirs)}, fraction {args.real_fraction}): "
              + ", ".join(d.name for d in dirs), file=sys.stderr)
        return MixedDataset(procedural, real, real_fraction=args.real_fraction, seed=getattr(args, "seed", 0))
    return procedural


def make_loss(cfg):
    """The trainer's loss: eq. 4 on the target images + inverse-depth L1 on the context depths."""
    from pipelines.training.losses import LossConfig, NVSLoss

    nvs = NVSLoss(LossConfig(perceptual_weight=cfg.perceptual_weight, context_depth_weight=cfg.depth_weight,
                             point_depth_weight=cfg.point_depth_weight,
                             gradient_weight=cfg.gradient_weight, vgg16_weights=cfg.vgg16_weights))

    def loss_fn(out, batch):
        points, render = out
        view = SimpleNamespace(image=render.image, depth=render.depth,
                               points=SimpleNamespace(depths=points.depths))
        return nvs(view, batch)

    return loss_fn


def make_validate(batch_fn, num: int = 4):
    """Render held-out procedural samples (ids below the training offset); PSNR + a PNG grid."""
    from pipelines.evaluation.baselines import nearest_view
    from pipelines.evaluation.metrics import psnr
    from pipelines.training.train import save_grid

    held_out = list(range(num))

    @torch.no_grad()
    def validate(model, step, out_dir: Path):
        was_training = model.training
        model.eval()
        device = next(model.parameters()).device
        batch = batch_fn(held_out).to(device)
        points, render = model(batch.context, batch.target_cameras)
        gt = batch.target_images
        near = nearest_view(batch.context.cameras, batch.context.images, batch.target_cameras)[0]
        rows = []
        for b in range(gt.shape[0]):
            np_img = lambda t: t.clamp(0, 1).permute(1, 2, 0).cpu().numpy()
            err = (render.image[b, 0] - gt[b, 0]).abs().mean(0, keepdim=True).expand(3, -1, -1) * 4
            rows.append([np_img(batch.context.images[b, 0]), np_img(batch.context.images[b, -1]),
                         np_img(gt[b, 0]), np_img(render.image[b, 0]), np_img(err)])
        save_grid(out_dir / "val" / f"step_{step:07d}.png", rows)
        if was_training:
            model.train()
        return {"psnr": float(psnr(render.image.clamp(0, 1), gt).mean()),
                "psnr_nearest": float(psnr(near, gt).mean())}

    return validate


def _with_validity_ramp(model_cfg, args: argparse.Namespace, cfg):
    """The preset's config with the validity ramp of ``--validity-ramp``, else of the checkpoint the run
    starts from (``--resume``'s last.pt or ``--init-checkpoint``), so resuming or fine-tuning a ramp model
    without repeating the flag does not silently train it with the hard mask."""
    from pointweave.checkpoint import load_checkpoint
    from pointweave.config import ModelConfig
    from pointweave.errors import PointWeaveError

    source = Path(cfg.out_dir) / "last.pt" if args.resume else cfg.init_checkpoint
    ramp = args.validity_ramp
    if source is not None and Path(source).exists():
        stored = load_checkpoint(source, expected_preset=cfg.preset).get("model_config")
        stored_ramp = ModelConfig.from_dict(stored).decoder.validity_ramp if stored else 0.0
        if args.resume and ramp is not None and ramp != stored_ramp:
            raise PointWeaveError(f"{source}: this run was trained with --validity-ramp {stored_ramp}; resume it "
                                  f"with that value (or without the option), not {ramp}")
        ramp = stored_ramp if ramp is None else ramp
    if ramp is None:
        return model_cfg
    return dataclasses.replace(model_cfg, decoder=dataclasses.replace(model_cfg.decoder, validity_ramp=ramp))


def run(args: argparse.Namespace) -> int:
    from pipelines.cli.from_config import config_from_args
    from pipelines.training.data import LoaderBatchFn, StepSampler, batch_fn_for
    from pipelines.training.train import TrainConfig, Trainer
    from pointweave.errors import PointWeaveError
    from pointweave.model import PointWeave
    from pointweave.presets import get_preset

    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    device = args.device
    if distributed and not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        dist.init_process_group(backend)
        if device.startswith("cuda"):
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
            torch.cuda.set_device(device)
    cfg = config_from_args(TrainConfig, args)  # every recipe flag; the data's are read below
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model_cfg = _with_validity_ramp(get_preset(cfg.preset), args, cfg)
    model = PointWeave(model_cfg)
    dataset = _dataset(args, cfg.image_size)
    if model_cfg.backbone.sparse_depth_input:
        from pipelines.training.sparse_aug import SparseAugment, SparseDepthDataset

        dataset = SparseDepthDataset(dataset, SparseAugment(drop_all=getattr(args, "sparse_drop", 0.3),
                                                            keep_min=getattr(args, "sparse_keep_min", 0.2),
                                                            seed=cfg.seed))
    rank = dist.get_rank() if dist.is_initialized() else 0
    world = dist.get_world_size() if dist.is_initialized() else 1
    if cfg.num_workers > 0:
        sampler = StepSampler(cfg.data_seed_offset, cfg.batch_size, rank=rank, world=world)
        batch_fn_raw = LoaderBatchFn(dataset, sampler, num_workers=cfg.num_workers)
    else:
        batch_fn_raw = batch_fn_for(dataset)
    batch_fn = lambda ids: batch_fn_raw(ids).to(device)
    # validation: the fixed held-out procedural samples (with --real-scenes too, so the curve stays comparable)
    validate_data = _procedural_dataset(args, cfg.image_size) if getattr(args, "real_scenes", None) else dataset
    validate = make_validate(batch_fn_for(validate_data)) if not args.scenes else None
    trainer = Trainer(model, cfg, batch_fn, make_loss(cfg), model_cfg.to_dict(), validate_fn=validate,
                      device=device)
    last = Path(cfg.out_dir) / "last.pt"
    if args.resume:
        if not last.exists():
            raise PointWeaveError(f"{last}: nothing to resume; start without --resume")
        trainer.resume(last)
        print(f"resumed from {last} at step {trainer.step}", file=sys.stderr)
    elif cfg.init_checkpoint:
        trainer.load_weights(cfg.init_checkpoint)
    elif last.exists():
        raise PointWeaveError(f"{last}: a run already exists in {cfg.out_dir}; pass --resume to continue it "
                              "or choose another --out")
    Path(cfg.out_dir).mkdir(parents=True, exist_ok=True)
    if rank == 0:
        import json

        (Path(cfg.out_dir) / "train_config.json").write_text(json.dumps(
            {"train": dataclasses.asdict(cfg), "model": model_cfg.to_dict(), "argv": sys.argv}, indent=1))
    from pipelines.cli.model_args import progress_bars

    try:
        with progress_bars(not getattr(args, "quiet", False)):
            trainer.fit()
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return 0
