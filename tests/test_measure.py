"""stats/measure.py: the measuring engine, written once for every decision space. On a discrete
run and on a box run alike: pieces of a window, measured apart and paired across their
boundaries, give the whole window's measures; and one non-finite rule holds (a pair touching a
non-finite update is out of the decision changes and of their denominator, has no churn, and the
note names the update), wherever the chunks and the pieces cut the window."""

import numpy as np
import pytest
import zarr
from handmade_runs import write_run
from test_box import write_ddpg_run

import volatility as vol
from volatility.stats.measure import RunVolatility, measure_piece

UPDATES = 10
BAD = 4  # the update whose weights are NaN
SWINGUP_GRID = "theta=-3.1416:3.1416:8,theta_dot=-10:10:6"


def write(space: str, root, nan: bool) -> vol.Run:
    """A run of ``space`` with 10 updates (weights kept at every one); with ``nan``, update 4's
    weights are NaN (in the first layer of a discrete run, the actor's last of a box run)."""
    if space == "discrete":
        path = write_run(root, "handmade-e3-s0", steps=100 * np.arange(UPDATES), members=3)
        name = "w0"
    else:
        path = write_ddpg_run(root, members=3, updates=UPDATES, checkpoint_every=1, drift=0.15)
        name = "actor_w2"
    if nan:
        array = zarr.open_array(path / "checkpoints.zarr" / name, mode="r+")
        values = array[:]
        values[BAD] = np.nan
        array[:] = values
    return vol.open_run(path)


def grid_of(run: vol.Run) -> vol.StateGrid:
    return (vol.StateGrid.parse(SWINGUP_GRID) if run.decision_space.kind == "discrete"
            else vol.StateGrid.for_run(run))


@pytest.fixture(scope="module", params=["discrete", "box"])
def runs(request, tmp_path_factory):
    """The same run twice, clean and with NaN weights at update 4 (read only)."""
    root = tmp_path_factory.mktemp(request.param)
    return (write(request.param, root / "clean", nan=False),
            write(request.param, root / "nan", nan=True))


def assert_same(a: RunVolatility, b: RunVolatility) -> None:
    assert a.pairs == b.pairs
    assert a.non_finite.tolist() == b.non_finite.tolist()
    np.testing.assert_array_equal(a.decision_changes.values, b.decision_changes.values)
    np.testing.assert_array_equal(a.change_fraction.values, b.change_fraction.values)
    np.testing.assert_array_equal(a.churn, b.churn)  # NaN where a pair touches update 4
    np.testing.assert_allclose(np.asarray(a.agreement), np.asarray(b.agreement), rtol=1e-6)
    assert a.notes == b.notes


@pytest.mark.parametrize("cuts", [(BAD,), (BAD + 1,), (3, 7), (1, BAD, BAD + 1, 9)])
@pytest.mark.parametrize("chunk", [1, 3])
def test_pieces_paired_across_boundaries_are_the_whole_window(runs, cuts, chunk):
    # the cuts put update 4 first in a piece, last in a piece and alone in one
    _, run = runs
    grid, index = grid_of(run), run.weight_updates
    whole = RunVolatility(run, index, grid, chunk=chunk, threads=1)
    bounds = [0, *cuts, len(index)]
    pieces = [measure_piece(run, index[a:b], grid, chunk, threads=1)
              for a, b in zip(bounds, bounds[1:])]
    assert_same(RunVolatility.from_pieces(run, index, pieces), whole)


@pytest.mark.parametrize("chunk", [2, 3, 4])
def test_a_pair_touching_a_non_finite_update_is_out_of_the_changes_and_their_denominator(runs,
                                                                                        chunk):
    # chunk 2 starts a chunk at update 4, chunk 3 ends one at update 5 and chunk 4 ends one at
    # update 3: a pair across a chunk boundary touches update 4 every time
    clean, run = runs
    grid, index = grid_of(run), run.weight_updates
    assert index.tolist() == list(range(UPDATES))
    measured = RunVolatility(run, index, grid, chunk=chunk, threads=1)
    pairs = [RunVolatility(clean, index[[i, i + 1]], grid, threads=1)
             for i in range(UPDATES - 1)]  # every pair of the clean run alone
    kept = [i for i in range(UPDATES - 1) if BAD not in (i, i + 1)]
    expected = sum(pairs[i].decision_changes for i in kept)
    assert measured.non_finite.tolist() == [BAD] and measured.pairs == len(kept) == 7
    np.testing.assert_array_equal(measured.decision_changes.values, expected.values)
    np.testing.assert_allclose(measured.change_fraction.values, expected.values / 7)
    assert np.isnan(measured.churn[[BAD - 1, BAD]]).all()
    np.testing.assert_allclose(measured.churn[kept], [pairs[i].churn[0] for i in kept])
    # the clean run counts every pair, and the two left out did change somewhere (so leaving
    # them out of the counts, not only of the denominator, is seen)
    whole = RunVolatility(clean, index, grid, chunk=chunk, threads=1)
    assert whole.pairs == UPDATES - 1 and not whole.notes
    assert int((pairs[BAD - 1].decision_changes + pairs[BAD].decision_changes).sum()) > 0
    (note,) = measured.notes
    assert f"(update {BAD};" in note and "over the 7 pairs left of 9" in note
