"""agents/core/cluster.py: dask.distributed is an optional extra. Without it, one machine trains
and analyses as before, and --workers/--scheduler are one line naming the extra."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from agents.core import cluster

TESTS = Path(__file__).parent

WITHOUT_DASK = """
import sys
sys.modules["dask"] = None  # what an environment without the extra looks like to an import
sys.modules["distributed"] = None
sys.path.insert(0, {tests!r})
from pathlib import Path
from conftest import train_tiny_runs
from volatility.cli.main import main
root = Path({root!r})
train_tiny_runs(root / "runs", sizes=(2,), seeds=(0,))
common = ["--window", "all", "--threads", "1", "--no-progress"]
print("serial", main(["analyze", str(root / "runs"), "--out", str(root / "a"), *common]))
print("workers", main(["analyze", str(root / "runs"), "--workers", "2", "--out",
                       str(root / "b"), *common]))
print("train", main(["train", "swingup", "--ensemble-size", "1", "--seeds", "0", "--steps",
                     "400", "--scheduler", "tcp://127.0.0.1:1", "--out", str(root / "c"),
                     "--no-progress"]))
print("imported", [m for m, v in sys.modules.items() if m.startswith(("dask", "distributed"))
                   and v is not None])
"""


def test_without_the_extra_the_cluster_is_one_line_naming_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(cluster.ClusterError) as caught:
        with cluster.cluster_client(workers=2):
            pass
    message = str(caught.value)
    assert message == cluster.MISSING and "'.[distributed]'" in message
    assert len(message.splitlines()) == 1


def test_one_machine_needs_no_dask_and_the_cli_names_the_extra(tmp_path):
    script = WITHOUT_DASK.format(tests=str(TESTS), root=str(tmp_path))
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env={**os.environ, "MPLBACKEND": "Agg"}, timeout=300)
    out = done.stdout.splitlines()
    assert "serial 0" in out, done.stderr[-2000:]
    assert (tmp_path / "a" / "volatility.nc").exists()
    assert "workers 2" in out and "train 2" in out and "imported []" in out
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == 2 and all(cluster.MISSING in line for line in errors), done.stderr
