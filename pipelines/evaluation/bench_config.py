"""What ``pointweave bench`` measures (:class:`BenchConfig`) and the clocks it can time with."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from pointweave.errors import PointWeaveError
from pointweave.model.budget import budget_setting
from pointweave.options import DECODER_PRECISIONS

__all__ = ["BenchConfig", "QUICK", "CLOCKS", "Clock", "UNTRAINED_BUDGETS", "STAGES"]

#: ``wall``: ``time.perf_counter``; ``cpu``: the process CPU time (with one thread on a busy machine other
#: processes do not inflate it).
Clock = Literal["wall", "cpu"]
CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.process_time}
#: budgets whose point count does not depend on the predicted depth (the only ones timed untrained;
#: the adaptive stride tests the photos' colours)
UNTRAINED_BUDGETS = ("stride4", "stride8", "adaptive")
#: the render stages whose times each row reports
STAGES = ("knn", "attention", "retrieval", "decoder")


@dataclass
class BenchConfig:
    """What ``pointweave bench`` measures: every preset × size × budget × K × precision."""

    sizes: tuple[int, ...] = (128, 256, 512)
    """Square output sizes; context views are encoded at that size."""
    Ks: tuple[int, ...] = (1, 2, 5, 10, 20, 40)
    """Neighbours per pixel K."""
    budgets: tuple[str, ...] = ("stride4", "stride8", "adaptive", "merge", "merge+conf")
    """Point budgets (:data:`pointweave.model.budget.BUDGET_SETTINGS` names)."""
    presets: tuple[str, ...] = ("cpu", "paper")
    """Model presets; one without shipped weights is timed with random weights."""
    precisions: tuple[str, ...] = ("float32",)
    """The decoder's precision (``RenderOptions.decoder_precision``): bfloat16 is the speed end on AMX CPUs
    and GPUs."""
    repeats: int = 3
    """Timed repeats per setting (the median counts)."""
    triplets: int = 2
    """Triplets per scene: the first is timed, all are scored."""
    gap: int = 2
    """Context views i, i + gap; the target between them."""
    clock: Clock = "wall"
    """What times the calls (:data:`CLOCKS`)."""
    device: str = "cpu"
    """Torch device."""
    checkpoint: str | None = None
    """Weights for the preset they were trained for, in place of the shipped ones."""
    seed: int = 0
    """Seed of random weights and of the point subsets of the growth sweep."""
    growth: bool = True
    """Measure the cost growth sweeps (first scene, first preset)."""
    growth_size: int = 256
    """Output size of the growth sweeps."""
    growth_K: int = 20
    """K of the growth sweeps."""
    growth_fractions: tuple[float, ...] = (0.0625, 0.125, 0.25, 0.5, 1.0)
    """Fractions of the stride-4 point set rendered in the render-vs-points sweep."""
    growth_sizes: tuple[int, ...] = (128, 256, 384, 512)
    """Target sizes of the render-vs-pixels sweep."""
    growth_views: tuple[int, ...] = (2, 3, 4, 6)
    """Context view counts of the encode-vs-views sweep."""
    progress: bool = True
    """Show a progress bar."""

    def check(self) -> None:
        """Raise :class:`PointWeaveError` (one line) for a grid that cannot be measured."""
        if not self.sizes or not self.Ks or not self.budgets or not self.presets:
            raise PointWeaveError("bench needs at least one size, K, budget and preset")
        for name in self.budgets:
            budget_setting(name)  # raises naming the valid ones
        if any(s < 16 or s % 4 for s in (*self.sizes, *self.growth_sizes, self.growth_size)):
            raise PointWeaveError("bench sizes must be multiples of 4 and at least 16")
        if any(k < 1 for k in (*self.Ks, self.growth_K)) or self.repeats < 1 or self.triplets < 1:
            raise PointWeaveError("bench needs K >= 1, --repeats >= 1 and --triplets >= 1")
        if self.clock not in CLOCKS:
            raise PointWeaveError(f"unknown clock {self.clock!r}; valid: {', '.join(CLOCKS)}")
        if not self.precisions or any(p not in DECODER_PRECISIONS for p in self.precisions):
            raise PointWeaveError(f"bench decoder precisions must be among {', '.join(DECODER_PRECISIONS)}, got "
                                  f"{', '.join(self.precisions) or 'none'}")
        if any(v < 2 for v in self.growth_views):
            raise PointWeaveError("encode growth needs >= 2 context views")


#: ``--quick``: seconds on a small scene (tests, a smoke check).
QUICK = BenchConfig(sizes=(64,), Ks=(5, 20), budgets=("stride4", "stride8", "merge", "merge+conf"), presets=("cpu",),
                    repeats=1, triplets=1, growth_size=64, growth_fractions=(0.25, 1.0), growth_sizes=(32, 64),
                    growth_views=(2, 3))

