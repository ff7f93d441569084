"""Figures of pixel runs: 3 and 4b (`volatility plot`), 10 (`volatility features`), the movie's
input frames; the low-dimensional figures and movies stay as they were."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from volatility.cli.main import main  # noqa: E402
from volatility.plots import training as tp  # noqa: E402
from volatility.report.figures import draw_training_figures, save_figures  # noqa: E402
from volatility.stats import curves as tc  # noqa: E402

PIXELS = "swingup-pixels"
TITLE = "cart-pole swing-up from pixels"


# --- Figures 3 and 4b ---------------------------------------------------------------------------

# N_e = 1: seed 0 solves at 2e4, seed 1 at 4e4, seed 2 never; N_e = 3: seeds 0 and 1 at 1e4, 3e4.
RETURNS = {(1, 0): [0, 1900, 800, 1850], (1, 1): [100, 200, 300, 1800],
           (1, 2): [-100, 0, 500, 1000], (3, 0): [1800, 1800, 1900, 1900],
           (3, 1): [0, 1000, 1800, -500]}


def hand_made(root: Path, task: str, sizes=(1, 3)) -> Path:
    """Runs with only run.json and evaluation.jsonl (all that `plot` reads), of task ``task``."""
    for (size, seed), returns in RETURNS.items():
        if size not in sizes:
            continue
        run = root / f"{task}-e{size}-s{seed}"
        run.mkdir(parents=True)
        lines = "".join(json.dumps({"episode": i + 1, "step": 10_000 * (i + 1), "update": i,
                                    "return": r}) + "\n" for i, r in enumerate(returns))
        (run / "evaluation.jsonl").write_text(lines)
        (run / "run.json").write_text(json.dumps({
            "format": "crowd-volatility-run", "format_version": 1, "algorithm": "other",
            "task": task, "seed": seed, "ensemble_size": size, "status": "complete",
            "complete_updates": 1, "config": {"solved_threshold": 1800.0}, "network": {},
            "counts": {"evaluations": len(returns), "evaluation_bytes": len(lines.encode())}}))
    return root


def test_pixel_runs_plot_figures_3_and_4b_named_for_the_task(tmp_path, capsys):
    root = hand_made(tmp_path / "runs", PIXELS)
    assert main(["plot", str(root), "--out", str(tmp_path / "out"), "--no-progress",
                 "--smooth", "1"]) == 0
    printed = capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "fig3.png", "fig4b.png", "forgetting.md", "forgetting.png", "runs.png"]
    assert f"Figure 3 ({TITLE}): mean evaluation return" in printed
    assert f"Figure 4b ({TITLE}): fraction of runs solved" in printed
    curves = tc.evaluation_curves(root)
    assert curves.attrs["task"] == PIXELS
    ax = tp.plot_learning_curves(curves)
    assert ax.get_title().startswith(f"Fig. 3: {TITLE}\nmean evaluation return over runs")
    threshold = [line for line in ax.lines if "solved threshold" in line.get_label()]
    assert [tuple(line.get_ydata()) for line in threshold] == [(1800.0, 1800.0)]  # run.json's
    mean = next(line for line in ax.lines if line.get_label().startswith("N_e = 1 "))
    np.testing.assert_allclose(mean.get_ydata(), np.mean([RETURNS[(1, s)] for s in range(3)], 0))
    ax = tp.plot_solved_fraction(curves)
    assert ax.get_title().startswith(f"Fig. 4b: {TITLE}\nfraction of runs solved (an "
                                     "evaluation return >= 1800)")
    single, triple = (line.get_ydata().tolist() for line in ax.lines[:2])
    assert single == pytest.approx([0, 0, 1 / 3, 1 / 3, 2 / 3])  # step 0, then 1e4 .. 4e4
    assert triple == [0, 0.5, 0.5, 1.0, 1.0]


def test_low_dimensional_plot_files_are_what_they_were(tmp_path, capsys):
    root = hand_made(tmp_path / "runs", "swingup")
    assert main(["plot", str(root), "--out", str(tmp_path / "cli"), "--no-progress"]) == 0
    assert "Figure 1a: mean evaluation return" in capsys.readouterr().out
    direct = tmp_path / "direct"  # the drawing itself, without the command's task naming
    direct.mkdir()
    save_figures(draw_training_figures(root), direct)
    names = sorted(p.name for p in direct.iterdir())
    assert names == ["fig1a.png", "fig1b.png", "fig2.png", "forgetting.md", "forgetting.png"]
    assert sorted(p.name for p in (tmp_path / "cli").iterdir()) == names
    for name in names:
        assert (tmp_path / "cli" / name).read_bytes() == (direct / name).read_bytes(), name
    ax = tp.plot_learning_curves(root)
    assert ax.get_title() == "Fig. 1a: mean evaluation return over runs, 95% bootstrap band"
    assert tp.plot_solved_fraction(root).get_title() == (
        "Fig. 1b: fraction of runs solved (an evaluation return >= 1800) by each step")


def test_runs_of_two_tasks_are_refused_in_one_line(tmp_path, capsys):
    root = tmp_path / "runs"
    hand_made(root, "swingup", sizes=(1,))
    hand_made(root, PIXELS, sizes=(3,))
    assert main(["plot", str(root), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "several tasks (swingup, swingup-pixels)" in err
    assert not (tmp_path / "out").exists()


def test_plot_reads_real_pixel_runs_and_draws_their_threshold(pixel_runs, tmp_path, capsys):
    assert main(["plot", str(pixel_runs), "--out", str(tmp_path), "--no-progress"]) == 0
    assert (tmp_path / "fig3.png").read_bytes().startswith(b"\x89PNG")
    ax = tp.plot_learning_curves(pixel_runs)
    assert any(tuple(line.get_ydata()) == (1800.0, 1800.0) for line in ax.lines)
