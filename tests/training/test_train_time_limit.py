"""The trainer's wall-clock budget (``TrainConfig.max_minutes``, ``pointweave train --max-minutes``): it stops,
checkpoints and logs the step it stopped at; without it nothing changes."""

from __future__ import annotations

import argparse
import csv
import itertools
from types import SimpleNamespace

import pytest
import torch
from torch import nn

from pipelines.training import train as train_mod
from pipelines.training.train import TrainConfig, Trainer
from pointweave.checkpoint import load_checkpoint


class Toy(nn.Module):
    """Stands in for PointWeave: the trainer only calls it and backpropagates the loss."""

    def __init__(self) -> None:
        super().__init__()
        self.renderer = nn.Linear(2, 1)

    def forward(self, context, target_cameras):
        return self.renderer(context)


def _trainer(tmp_path, **cfg) -> Trainer:
    config = TrainConfig(out_dir=str(tmp_path / "run"), steps=100, warmup_steps=1, log_every=10,
                         checkpoint_every=1000, num_workers=0, **cfg)
    batch = SimpleNamespace(context=torch.ones(4, 2), target_cameras=None)
    loss_fn = lambda out, b: ((out ** 2).mean(), {})
    return Trainer(Toy(), config, lambda ids: batch, loss_fn, {"toy": True})


def _logged_steps(tmp_path) -> list[int]:
    with (tmp_path / "run" / "train_log.csv").open() as fh:
        return [int(row["step"]) for row in csv.DictReader(fh)]


def test_the_budget_stops_checkpoints_and_logs_the_last_step(tmp_path, monkeypatch):
    clock = itertools.count(0.0, 10.0)  # every reading 10 s later than the last
    monkeypatch.setattr(train_mod.time, "perf_counter", lambda: next(clock))
    trainer = _trainer(tmp_path, max_minutes=0.5)  # 30 s: the third step ends at 30 s
    trainer.fit()
    assert trainer.step == 3
    assert load_checkpoint(tmp_path / "run" / "last.pt")["train"]["step"] == 3
    assert _logged_steps(tmp_path) == [3]  # logged although log_every is 10


def test_without_a_budget_it_runs_every_step(tmp_path):
    trainer = _trainer(tmp_path)
    assert trainer.cfg.max_minutes is None  # the default: today's behaviour
    trainer.fit(steps=12)
    assert trainer.step == 12 and _logged_steps(tmp_path) == [10, 12]


def test_the_option_reaches_the_config_and_refuses_zero(capsys):
    from pipelines.cli import main
    from pipelines.cli import train as train_cmd

    parser = argparse.ArgumentParser()
    train_cmd.add_arguments(parser)
    assert parser.parse_args([]).max_minutes is None
    assert parser.parse_args(["--max-minutes", "7.5"]).max_minutes == 7.5
    with pytest.raises(SystemExit) as exc:
        main(["train", "--max-minutes", "0"])
    assert exc.value.code == 2 and "--max-minutes" in capsys.readouterr().err


@pytest.mark.slow
def test_pointweave_train_stops_on_the_clock(tmp_path):
    from pipelines.cli import main

    out = tmp_path / "run"
    tiny = ["--preset", "cpu", "--size", "32x32", "--batch-size", "1", "--workers", "0", "--validate-every", "1000",
            "--log-every", "1000", "--warmup", "1"]
    assert main(["train", "-o", str(out), "--steps", "1000", "--max-minutes", "0.0001", *tiny]) == 0
    assert load_checkpoint(out / "last.pt")["train"]["step"] == 1
