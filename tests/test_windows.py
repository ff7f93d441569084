"""data/windows.py: the solved, step and all windows, and their errors."""


import pytest
from handmade_runs import evaluation, write_run

import volatility as vol
from volatility.data.windows import EmptyWindowError, NeverSolvedError, parse_window

# --- windows ----------------------------------------------------------------------------------


STEPS = [0] + [s for s in range(40_000, 200_001, 40_000) for _ in range(2)]  # 2 updates a step


def test_solved_window_starts_at_the_later_of_solving_and_1e5_steps(tmp_path):
    # Solves at step 40k (update 2): the window starts at the first update at >= 1e5 (120k).
    early = write_run(tmp_path, "early", steps=STEPS, evaluations=[
        evaluation(40_000, 2, 150), evaluation(80_000, 4, 10), evaluation(120_000, 6, 150)])
    index = vol.select_window(vol.open_run(early), "solved")
    assert index.tolist() == [5, 6, 7, 8, 9, 10]
    # Solves at step 160k (update 8; the update recorded, not the step, decides).
    late = write_run(tmp_path, "late", steps=STEPS, evaluations=[
        evaluation(40_000, 2, 10), evaluation(160_000, 8, 150), evaluation(200_000, 10, 150)])
    assert vol.select_window(vol.open_run(late), "solved").tolist() == [8, 9, 10]
    # A writer that records no update field: the last update made by that step.
    no_update = write_run(tmp_path, "no-update", steps=STEPS, evaluations=[
        {"step": 160_000, "return": 150.0}])
    assert vol.select_window(vol.open_run(no_update), "solved").tolist() == [8, 9, 10]


def test_step_and_all_windows(tmp_path):
    run = vol.open_run(write_run(tmp_path, "r", steps=STEPS))
    assert vol.select_window(run, (80_000, 120_000)).tolist() == [3, 4, 5, 6]
    assert vol.select_window(run, "8e4:1.2e5").tolist() == [3, 4, 5, 6]
    assert vol.select_window(run, "all").tolist() == list(range(len(STEPS)))
    assert vol.select_window(run, "160000:").tolist() == [7, 8, 9, 10]


def test_a_run_that_never_solved_has_no_solved_window(tmp_path):
    run = vol.open_run(write_run(tmp_path, "never", steps=STEPS,
                                 evaluations=[evaluation(40_000, 2, 10)]))
    with pytest.raises(NeverSolvedError, match="never solved"):
        vol.select_window(run, "solved")


@pytest.mark.parametrize("window", [(1e6, 2e6), (0, 0), "solved"])
def test_empty_windows_are_errors(tmp_path, window):
    # Solved at update 2, but the run ends before 1e5 steps: the solved window is empty too.
    run = vol.open_run(write_run(tmp_path, "short", steps=STEPS[:3],
                                 evaluations=[evaluation(40_000, 2, 150)]))
    with pytest.raises(EmptyWindowError, match="empty"):
        vol.select_window(run, window)


@pytest.mark.parametrize("text", ["", "sometimes", "1:2:3", "a:b", "5:1"])
def test_malformed_windows_are_value_errors(text):
    with pytest.raises(ValueError, match="window"):
        parse_window(text)


def test_parse_window():
    assert parse_window("solved") == "solved" and parse_window("ALL") == "all"
    assert parse_window("1e5:3e5") == (1e5, 3e5) and parse_window(":5") == (0.0, 5.0)
