"""`--device`: the analysis on a GPU gives the CPU's Q (where torch sees one); without one, a
device that is not there is one line, exit 2, naming what torch sees."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import train_tiny_runs

import volatility as vol
from volatility.stats.qvalues import analysis_device

GPU = torch.cuda.is_available()


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    return train_tiny_runs(tmp_path_factory.mktemp("runs"), sizes=(3,), seeds=(0,))


def test_an_unknown_device_is_refused_naming_the_fix():
    with pytest.raises(ValueError, match="not a torch device"):
        analysis_device("gpu0")
    with pytest.raises(ValueError, match="not supported"):
        analysis_device("meta")
    assert analysis_device(None) == torch.device("cpu")


@pytest.mark.skipif(GPU, reason="this machine has a GPU")
def test_analyze_on_cuda_without_a_gpu_is_one_line_exit_2(tiny_runs, tmp_path):
    done = subprocess.run([sys.executable, "-m", "volatility", "analyze", str(tiny_runs),
                           "--window", "all", "--device", "cuda", "--out", str(tmp_path / "a")],
                          capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "volatility analyze: error: --device: device 'cuda' is not available: torch sees no "
        "GPU (available: cpu)"]
    assert not (tmp_path / "a").exists()


@pytest.mark.skipif(not GPU, reason="needs a GPU")
def test_q_on_the_gpu_is_the_cpus(tiny_runs):
    run = next(iter(vol.open_runs(tiny_runs)))
    cpu = vol.q_values(run, updates=slice(-3, None))
    gpu = vol.q_values(run, updates=slice(-3, None), device="cuda")
    np.testing.assert_allclose(gpu.values, cpu.values, rtol=1e-4, atol=1e-5)
