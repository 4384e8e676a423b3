"""The C kernels are built per instruction set (AVX-512, AVX2 + FMA, portable), chosen by the CPU's
features or forced by ``$POINTWEAVE_KERNEL_ISA``; every path this CPU runs matches the reference."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from pointweave.model import fused, kernels

REPO = Path(__file__).resolve().parents[2]
AVX512_CPU = "flags : fpu sse2 avx avx2 fma bmi1 bmi2 f16c movbe avx512f avx512bw avx512cd avx512dq avx512vl"
AVX2_CPU = "flags : fpu sse2 avx avx2 fma bmi1 bmi2 f16c movbe"
OLD_CPU = "flags : fpu sse2 sse4_2 avx"


def test_levels_follow_the_cpu_flags():
    assert kernels.supported_isas(AVX512_CPU, "x86_64") == ["avx512", "avx2", "portable"]
    assert kernels.supported_isas(AVX2_CPU, "x86_64") == ["avx2", "portable"]
    assert kernels.supported_isas(OLD_CPU, "x86_64") == ["portable"]
    # AVX-512 F alone (no DQ/VL) is not x86-64-v4
    assert kernels.supported_isas(AVX2_CPU + " avx512f", "x86_64") == ["avx2", "portable"]
    assert kernels.supported_isas(AVX512_CPU, "aarch64") == ["portable"]
    assert kernels.supported_isas()[-1] == "portable"


def test_auto_is_the_fastest_this_cpu_runs(monkeypatch):
    monkeypatch.delenv(kernels.ISA_ENV, raising=False)
    assert kernels.isa() == kernels.supported_isas()[0]
    monkeypatch.setenv(kernels.ISA_ENV, "auto")
    assert kernels.isa() == kernels.supported_isas()[0]
    monkeypatch.setenv(kernels.ISA_ENV, "portable")
    assert kernels.isa() == "portable"


@pytest.mark.parametrize("wanted", ["avx512", "bogus"])
def test_a_level_this_cpu_cannot_run_is_refused_in_one_line(monkeypatch, wanted):
    if wanted in kernels.supported_isas():
        pytest.skip(f"this CPU runs {wanted}")
    monkeypatch.setattr(kernels, "_warned", set())
    monkeypatch.setenv(kernels.ISA_ENV, wanted)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert kernels.isa() == kernels.supported_isas()[0]
        assert kernels.isa() == kernels.supported_isas()[0]
    assert len(caught) == 1, [str(w.message) for w in caught]
    message = str(caught[0].message)
    assert "\n" not in message and wanted in message and f"using {kernels.supported_isas()[0]}" in message


@pytest.mark.parametrize("name", kernels.ISAS)
def test_every_level_has_flags_this_compiler_takes(name):
    cc = kernels._compiler()
    if cc is None:
        pytest.skip("no C compiler")
    flags = kernels._arch_flags(cc, name)
    assert ("-march=native" not in flags) and (flags == [] if name == "portable" else len(flags) >= 1)


@pytest.mark.skipif(not fused.available(), reason="no C compiler: the kernels fall back to PyTorch")
@pytest.mark.parametrize("name", kernels.ISAS)
def test_kernels_built_for_each_level_match_the_reference(name):
    """The fused-attention and binned-KNN test files, run with the kernels forced to ``name``."""
    if name not in kernels.supported_isas():
        pytest.skip(f"this CPU cannot run {name} (it runs {', '.join(kernels.supported_isas())})")
    env = dict(os.environ, **{kernels.ISA_ENV: name, "OMP_NUM_THREADS": "1"})
    probe = subprocess.run([sys.executable, "-c", "from pointweave.model import kernels; print(kernels.isa())"],
                           env=env, capture_output=True, text=True, timeout=60)
    assert probe.stdout.strip() == name, probe.stderr
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                           "tests/model/test_fused_attention.py", "tests/model/test_knn_binned.py"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert " passed" in proc.stdout and "skipped" not in proc.stdout.splitlines()[-1], proc.stdout[-500:]


@pytest.mark.skipif(not fused.available(), reason="no C compiler: the kernels fall back to PyTorch")
def test_levels_with_fma_agree_bit_for_bit_and_portable_to_rounding(monkeypatch):
    """Same arithmetic on every level (the sines in double, the sums as fused multiply-adds where the
    CPU has them): AVX-512 and AVX2 give the same bits; the portable build, without FMA, rounds."""
    from pointweave.model import PointWeave
    from pointweave.model.synthetic import toy_views

    torch.manual_seed(0)
    model = PointWeave("cpu").eval()
    with torch.no_grad():
        model.attention.f_theta.weight.mul_(30)
        model.attention.u_theta.weight.mul_(10)
    ctx, tgt = toy_views(height=32, width=32, targets=1, seed=0)
    outputs = {}
    for name in kernels.supported_isas():
        monkeypatch.setenv(kernels.ISA_ENV, name)
        with torch.no_grad():
            pts = model.encode(ctx)
            outputs[name] = model.render(pts, tgt[:, 0]).image
    levels = list(outputs)
    fma_levels = [n for n in levels if n != "portable"]
    for a, b in zip(fma_levels, fma_levels[1:], strict=False):
        assert torch.equal(outputs[a], outputs[b]), (a, b)
    for name in fma_levels:
        torch.testing.assert_close(outputs[name], outputs["portable"], atol=1e-4, rtol=1e-4)
    assert all(torch.isfinite(out).all() for out in outputs.values())


@pytest.mark.parametrize("name", kernels.ISAS)
def test_every_kernel_compiles_for_every_level_even_one_this_cpu_cannot_run(name, tmp_path):
    """The AVX-512 source path is compiled here even on an AVX2 machine (it cannot be run there)."""
    from pointweave.model import knn_binned

    cc = kernels._compiler()
    if cc is None:
        pytest.skip("no C compiler")
    sources = {"fused_attend": fused._SOURCE_PATH.read_text(), "knn_binned": knn_binned._SOURCE}
    for kernel, source in sources.items():
        src = tmp_path / f"{kernel}.c"
        src.write_text(source)
        proc = subprocess.run([cc, *kernels._FLAGS, "-ffp-contract=off", *kernels._arch_flags(cc, name), str(src),
                               "-o", str(tmp_path / f"{kernel}-{name}.so"), "-lm"], capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert (tmp_path / f"{kernel}-{name}.so").stat().st_size > 1000
