"""`volatility analyze` on a dask cluster: the runs (and pieces of their windows) as tasks on a
LocalCluster of 2 worker processes give the serial volatility.nc, array for array, on real
swing-up runs (with NaN weights at piece boundaries, and pieces of a few updates) and on DDPG
runs; a failing task is one line naming its run; a URL without --out is refused."""

import json
import shutil
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import test_pixel_analysis as pixels  # noqa: E402
import torch  # noqa: E402
import xarray as xr  # noqa: E402
import zarr  # noqa: E402
from test_box import write_ddpg_run  # noqa: E402

import agents.tasks  # noqa: E402
import volatility as vol  # noqa: E402
from agents.core.cluster import cluster_client  # noqa: E402
from volatility.cli.main import main  # noqa: E402
from volatility.data.records import RunError  # noqa: E402
from volatility.stats import (  # noqa: E402
    analysis,
    cluster_analysis,
    discrete,
)
from volatility.stats.analysis import analyze  # noqa: E402

GRID = vol.StateGrid({"theta": (-3.0, 3.0, 24), "theta_dot": (-8.0, 8.0, 20)})


@pytest.fixture(scope="module")
def swingup(tmp_path_factory) -> Path:
    """Real swing-up runs of the crowd Q-learner: N_e = 1 and 3, seeds 0 and 1, 16 updates."""
    root = tmp_path_factory.mktemp("swingup")
    assert main(["train", "swingup", "--ensemble-size", "1", "3", "--seeds", "0-1", "--steps",
                 "3000", "--threads", "1", "--out", str(root), "--no-progress"]) == 0
    return root


@pytest.fixture(scope="module")
def damaged(swingup, tmp_path_factory) -> Path:
    """A copy of :func:`swingup` with NaN weights where pieces of 4 updates meet: all of the
    e3-s0 run's update 4 (the first of a piece) and one member of its update 11 (the last of
    one), and the e1-s1 run's updates 7 and 8 (both sides of a boundary)."""
    root = Path(shutil.copytree(swingup, tmp_path_factory.mktemp("damaged") / "runs"))
    for name, update, member in (("swingup-crowdq-e3-s0", 4, slice(None)),
                                 ("swingup-crowdq-e3-s0", 11, 1),
                                 ("swingup-crowdq-e1-s1", 7, slice(None)),
                                 ("swingup-crowdq-e1-s1", 8, slice(None))):
        group = zarr.open_group(root / name / "checkpoints.zarr", mode="r+",
                                use_consolidated=False)
        w0 = group["w0"]
        values = w0[update]
        values[member] = np.nan
        w0[update] = values
    return root


@pytest.fixture(scope="module")
def cluster():
    """One LocalCluster of 2 single-threaded worker processes for the module."""
    with cluster_client(workers=2) as client:
        yield client


class Counting:
    """A client that counts the tasks submitted through it, by function name."""

    def __init__(self, client):
        self.client = client
        self.submitted: list[str] = []

    def submit(self, function, *args, **kwargs):
        self.submitted.append(function.__name__)
        return self.client.submit(function, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.client, name)


def assert_same(serial: xr.Dataset, distributed: xr.Dataset) -> None:
    """The same Dataset: every variable and coordinate equal in dtype, dims and bits (NaN
    where NaN), and the same attributes."""
    xr.testing.assert_identical(serial, distributed)
    assert set(serial.variables) == set(distributed.variables)
    for name, variable in serial.variables.items():
        other = distributed.variables[name]
        assert variable.dtype == other.dtype and variable.dims == other.dims, name
        if variable.dtype.kind == "f":
            assert np.array_equal(variable.values.view(np.uint8), other.values.view(np.uint8)), name
        else:
            assert np.array_equal(variable.values, other.values), name
        assert variable.attrs == other.attrs, name
    assert serial.attrs == distributed.attrs


def test_the_cluster_gives_the_serial_dataset(swingup, cluster):
    runs = vol.open_runs(swingup)
    # 2 threads here, 1 per task there: on the default 64 x 64 grid the fast kernel evaluates
    # each network on its own, so how the networks are shared out does not change a bit
    serial = vol.analyze(runs, window="all", progress=False, threads=2)
    counting = Counting(cluster)
    distributed = vol.analyze(runs, window="all", progress=False, client=counting)
    assert counting.submitted == ["_piece_task"] * 4  # one task per run: short windows
    assert_same(serial, distributed)
    assert distributed["run_window_updates"].values.tolist() == [16] * 4


def test_pieces_of_a_few_updates_merge_exactly_across_nan_weights(damaged, cluster):
    runs = vol.open_runs(damaged)
    # the same chunks, 2 threads here and 1 per task there: on a grid this small the fast
    # kernel takes several networks per block, and one alone in its block goes as a batch
    serial = vol.analyze(runs, GRID, window="all", progress=False, chunk=2, threads=2)
    notes = json.loads(serial.attrs["notes"])
    assert len(notes) == 2 and all("Q is not finite" in note for note in notes)
    counting = Counting(cluster)
    pieces = vol.analyze(runs, GRID, window="all", progress=False, client=counting, chunk=2,
                         task_updates=3)  # rounded up to whole chunks: pieces of 4 updates
    assert counting.submitted == ["_piece_task"] * 16
    assert_same(serial, pieces)
    # the boundary pairs touching a NaN update are left out, the others counted
    churn = pieces["run_churn"].values[list(pieces["run_name"].values).index(
        "swingup-crowdq-e1-s1")]
    assert np.isnan(churn[[6, 7, 8]]).all() and np.isfinite(churn[[2, 3, 10, 11]]).all()


def test_the_command_line_on_a_scheduler_writes_the_same_file(swingup, cluster, tmp_path,
                                                               capsys):
    grid = "theta=-pi:pi:16,theta_dot=-10:10:12"
    address = cluster.scheduler.address
    assert main(["analyze", str(swingup), "--window", "all", "--grid", grid, "--out",
                 str(tmp_path / "cluster"), "--scheduler", address]) == 0
    printed = capsys.readouterr()
    assert "task" in printed.err  # the progress bar counts tasks
    serial = vol.analyze(vol.open_runs(swingup), vol.StateGrid.parse(grid), window="all",
                         progress=False, threads=2)  # not the tasks' thread count
    serial.to_netcdf(tmp_path / "serial.nc")
    with xr.open_dataset(tmp_path / "serial.nc") as serial, \
            xr.open_dataset(tmp_path / "cluster" / "volatility.nc") as distributed:
        assert_same(serial.load(), distributed.load())
    page = (tmp_path / "cluster" / "index.html").read_text()
    assert "--scheduler" in page  # the command as given


def test_ddpg_curves_and_maps_on_the_cluster_are_the_serial_ones(tmp_path, cluster):
    for members in (1, 3):
        for seed in (0, 1):
            write_ddpg_run(tmp_path, members=members, seed=seed, updates=8 + 2 * seed,
                           checkpoint_every=2)
    runs = vol.open_runs(tmp_path)
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # the tasks' thread count
    try:
        serial = analyze(runs, progress=False, tolerance=0.2, chunk=2)
    finally:
        torch.set_num_threads(before)
    counting = Counting(cluster)
    distributed = analyze(runs, progress=False, tolerance=0.2, chunk=2, client=counting)
    assert sorted(counting.submitted) == ["_curves_task"] * 4 + ["_piece_task"] * 4
    assert_same(serial, distributed)
    assert distributed["run_map_pairs"].values.tolist() == [4, 5, 4, 5]


def test_a_failing_task_is_one_line_naming_its_run(swingup, cluster, tmp_path):
    copy = Path(shutil.copytree(swingup, tmp_path / "runs"))
    runs = vol.open_runs(copy)  # opened here; then a store goes missing before the workers
    shutil.rmtree(copy / "swingup-crowdq-e3-s1" / "checkpoints.zarr")  # open it themselves
    with pytest.raises(RunError) as caught:
        vol.analyze(runs, GRID, window="all", progress=False, client=cluster)
    message = str(caught.value)
    assert isinstance(caught.value, cluster_analysis.ClusterTaskError)
    assert "swingup-crowdq-e3-s1" in message and "checkpoints.zarr" in message
    assert "\n" not in message


@pytest.mark.parametrize("args, expected", [
    (["analyze", "s3://bucket/runs"],
     "give --out, a local folder, for runs read from s3://bucket/runs"),
    (["analyze", "RUNS", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
     "--workers and --scheduler contradict each other"),
    (["analyze", "RUNS", "--workers", "0"], "--workers must be at least 1, got 0"),
])
def test_refusals_are_one_line(args, expected, swingup, capsys):
    args = [str(swingup) if a == "RUNS" else a for a in args]
    assert main(args) == 2
    error = capsys.readouterr().err
    assert expected in error and error.count("\n") == 1 and "Traceback" not in error


def test_a_url_with_out_reaches_open_runs_as_given(tmp_path, capsys, monkeypatch):
    seen = []

    def open_runs(location):
        seen.append(location)
        raise RunError(f"{location} holds no runs (the test's stand-in store)")

    monkeypatch.setattr(sys.modules["volatility.data.runs"], "open_runs", open_runs)
    url = "s3://bucket/some/runs"
    assert main(["analyze", url, "--out", str(tmp_path / "out")]) == 2
    assert seen == [url]
    assert "s3://bucket/some/runs holds no runs" in capsys.readouterr().err


@pytest.fixture
def pixel_task(monkeypatch):
    """The pixel stand-in task of tests/test_pixel_analysis.py, for its runs."""
    real = agents.tasks.get

    def get(task_id, settings=None):
        return (pixels.StandInPixels.from_settings(settings) if task_id == pixels.STANDIN
                else real(task_id, settings))

    monkeypatch.setattr(agents.tasks, "get", get)


def test_the_task_bodies_give_the_serial_measures_of_records_and_sparse_weights(tmp_path,
                                                                               pixel_task):
    """The records task and the sparse-weights note task (run here, in this process: the
    pixel stand-in task these runs render with is this module's), against analyze_run."""
    run = vol.open_run(pixels.write_cnn_run(tmp_path, members=3, updates=12, every=4))
    where = cluster_analysis.location_of(run)
    grid = vol.StateGrid(state_variables=run.state_variables)
    serial = analysis.analyze_run(run, window="all")
    plan = analysis.plan_window(run, grid, "all", 0, "auto")
    assert plan.records and serial.source == "records"
    parts = cluster_analysis.grid_parts(grid)
    state = discrete._records_task(where, plan.index, parts, None, 1, None)
    space = discrete.DiscreteAnalysis([run], grid, None, 0, "auto")
    again = space.from_tasks(run, plan, {"records": {0: state}})
    other = vol.StateGrid.for_run(run, {"theta": (-3.0, 3.0, 5), "theta_dot": (-8.0, 8.0, 4)})
    sparse = analysis.analyze_run(run, other, window="all")
    plan = analysis.plan_window(run, other, "all", 0, "auto")
    assert plan.sparse and plan.kept.tolist() == [0, 4, 8, 9, 12]
    parts = cluster_analysis.grid_parts(other)
    pieces = [cluster_analysis._piece_task(where, plan.kept[a:a + 2], parts, 1,
                                   1, None) for a in (0, 2, 4)]
    merged = analysis.RunVolatility.from_pieces(run, plan.kept, pieces)
    merged.notes.append(discrete._note_task(where, plan.index, plan.kept))
    for one, two in ((serial, again), (sparse, merged)):
        for name in ("decision_changes", "change_fraction", "majority_size", "q_final"):
            np.testing.assert_array_equal(getattr(one, name).values, getattr(two, name).values)
        np.testing.assert_array_equal(one.churn, two.churn)
        assert one.notes == two.notes and one.pairs == two.pairs and one.source == two.source
