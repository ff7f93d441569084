"""Figures 4a, 4b and 5 (`volatility plot`: volatility.stats.episodes, volatility.plots.episodes)
from hand-made evaluation records in the run format: returns and solving against training
episodes, the solutions Figure 5 draws, and the figures chosen by what the records hold."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from volatility.cli.main import main  # noqa: E402
from volatility.plots import episodes as dp  # noqa: E402
from volatility.report.figures import FIGURE_SETS, draw_training_figures, figure_set  # noqa: E402, E501
from volatility.stats import episodes as td  # noqa: E402

NAMES = ["hull_angle", "hull_angular_velocity", "hull_velocity_x", "hull_velocity_y",
         "hip1_angle", "hip1_speed", "knee1_angle", "knee1_speed", "leg1_contact",
         "hip2_angle", "hip2_speed", "knee2_angle", "knee2_speed", "leg2_contact",
         *[f"lidar{i}" for i in range(10)]]


def ddpg_meta(size: int, seed: int, lines: str, count: int, threshold=300.0) -> dict:
    """A version-2 run.json of a DDPG run as the learner writes it (what `plot` reads of it)."""
    return {
        "format": "crowd-volatility-run", "format_version": 2, "algorithm": "ddpg",
        "task": {"id": "gym", "env_id": "BipedalWalker-v3",
                 "settings": {"env_id": "BipedalWalker-v3", "kwargs": {},
                              "evaluation_steps": 2000, "exploration_cap": 1600},
                 "state": [{"name": n, "units": "", "wrap": None} for n in NAMES],
                 "grid": {"hull_angle": [-0.5, 0.5, 64],
                          "hull_angular_velocity": [-0.2, 0.2, 64]},
                 "fixed": "reference", "reference_state": [0.0] * 24, "start_state": None,
                 "evaluation": {"steps": 2000, "solved_threshold": 300.0}},
        "seed": seed, "ensemble_size": size, "status": "complete", "complete_updates": 1,
        "counts": {"updates": 1, "checkpoints": 1, "evaluations": count,
                   "evaluation_bytes": len(lines.encode())},
        "config": {} if threshold is None else {"solved_threshold": threshold},
        "action_space": {"kind": "box", "low": [-1.0] * 4, "high": [1.0] * 4,
                         "names": ["hip1", "knee1", "hip2", "knee2"]},
        "decision_model": {"kind": "ddpg"}, "checkpoint_every": 1000,
        "stores": {"checkpoints.zarr": {"rows": "checkpoints", "arrays": {}}},
    }


def rewards_of(size: int, seed: int, episode: int, steps: int = 40) -> list[float]:
    """Rewards that tell the evaluation apart: a ramp whose level is the size, seed, episode."""
    level = size + seed / 10 + episode / 1e4
    return [round(level + 0.01 * t, 6) for t in range(steps)]


def record(size: int, seed: int, episode: int, ret: float, **changes) -> dict:
    rewards = rewards_of(size, seed, episode)
    out = {"episode": episode, "step": 100 * episode, "update": 20 * episode, "return": ret,
           "length": len(rewards), "distance": 20.0, "traversed": ret >= 300,
           "solved": ret >= 300, "env_seed": 7 * episode, "rewards": rewards}
    return out | changes


def write_run(root: Path, size: int, seed: int, records: list[dict], **meta) -> Path:
    run = root / f"bipedalwalker-v3-ddpg-e{size}-s{seed}"
    run.mkdir(parents=True)
    lines = "".join(json.dumps(r) + "\n" for r in records)
    (run / "evaluation.jsonl").write_text(lines)
    (run / "run.json").write_text(json.dumps(ddpg_meta(size, seed, lines, len(records),
                                                       **meta)))
    return run


# Evaluations every 5 episodes. N_e = 1: seed 0 solves at episode 15, seed 1 never;
# N_e = 3: seed 0 at 5, seed 1 at 10.
RETURNS = {(1, 0): [0, 100, 350, 200], (1, 1): [0, 0, 0, -50],
           (3, 0): [310, 320, 330, 340], (3, 1): [0, 300, 10, 400]}
EPISODES = [5, 10, 15, 20]


@pytest.fixture()
def runs(tmp_path) -> Path:
    root = tmp_path / "biped"
    for (size, seed), returns in RETURNS.items():
        write_run(root, size, seed, [record(size, seed, e, r) for e, r in zip(EPISODES,
                                                                              returns)])
    return root


def test_returns_and_solving_against_training_episodes(runs):
    curves = td.episode_curves(runs, solutions_after=5)
    assert list(curves["episode"].values) == EPISODES
    assert list(curves["first_solve_episode"].values) == [15, -1, 5, 10]
    stats = td.episode_learning_curves(curves)
    np.testing.assert_allclose(stats["mean"].sel(ensemble_size=1).values, [0, 50, 175, 75])
    np.testing.assert_allclose(stats["mean"].sel(ensemble_size=3).values, [155, 310, 170, 370])
    fraction = td.episode_solved_fraction(curves)
    assert fraction.sel(ensemble_size=1).values.tolist() == [0, 0, 0.5, 0.5]
    assert fraction.sel(ensemble_size=3).values.tolist() == [0.5, 1, 1, 1]
    ax = dp.plot_episode_solved(curves, ax=Figure().add_subplot())
    assert ax.get_xlabel() == "training episodes"
    assert ax.get_title().startswith("Fig. 4b: bipedal walker (BipedalWalker-v3)\nfraction")
    assert ax.lines[1].get_ydata().tolist() == [0, 0.5, 1, 1, 1]  # episode 0, then 5 .. 20
    ax = dp.plot_episode_returns(curves, ax=Figure().add_subplot())
    mean = next(line for line in ax.lines if line.get_label().startswith("N_e = 3 "))
    np.testing.assert_allclose(mean.get_ydata(), [155, 310, 170, 370])


def test_solutions_are_the_solved_evaluations_after_the_episode_threshold(runs):
    curves = td.episode_curves(runs, solutions_after=10)  # episode > 10
    found = set(zip(curves["solution_run"].values.tolist(),
                    curves["solution_episode"].values.tolist()))
    assert found == {("bipedalwalker-v3-ddpg-e1-s0", 15), ("bipedalwalker-v3-ddpg-e3-s0", 15),
                     ("bipedalwalker-v3-ddpg-e3-s0", 20), ("bipedalwalker-v3-ddpg-e3-s1", 20)}
    k = int(np.flatnonzero(curves["solution_episode"].values == 15)[0])
    np.testing.assert_allclose(curves["rewards"].values[k], rewards_of(1, 0, 15), rtol=1e-6)
    hist = td.reward_histograms(curves)  # fewer than ten: all of them
    assert hist["available"].values.tolist() == [1, 3] == hist["drawn"].values.tolist()
    assert hist["steps"].values.tolist() == [40, 120]
    assert hist["count"].sum("bin").values.tolist() == [40, 120]
    np.testing.assert_allclose(hist["fraction"].sum("bin").values, [1, 1])
    np.testing.assert_allclose(hist["mean_reward"].sel(ensemble_size=1),
                               np.mean(rewards_of(1, 0, 15)))
    # the paper's efficiency: reward over distance travelled (20 per solution)
    np.testing.assert_allclose(hist["reward_per_distance"].sel(ensemble_size=1),
                               np.sum(rewards_of(1, 0, 15)) / 20)
    late = td.reward_histograms(td.episode_curves(runs))  # the default: after episode 1000
    assert late["drawn"].values.tolist() == [0, 0] and np.isnan(late["fraction"]).all()
    assert dp.reward_panel_title(late, 3) == "N_e = 3: no solution after episode 1000"


def test_figure5_draws_ten_solutions_with_default_rng_2019(tmp_path):
    """12 and 25 solutions: ten drawn, exactly as default_rng(2019).choice over the solutions
    ordered by seed and episode; each size drawn afresh from the seed."""
    root = tmp_path / "many"
    for size, seeds in ((1, (0, 1, 2)), (5, (0, 1, 2, 3, 4))):
        for seed in seeds:
            episodes = range(1000, 1000 + 5 * (5 if size == 5 else 4) + 1, 5)
            write_run(root, size, seed, [record(size, seed, e, 320.0) for e in episodes])
    curves = td.episode_curves(root)  # episode 1000 itself is not after 1000
    hist = td.reward_histograms(curves)
    for size, per_run in ((1, 4), (5, 5)):
        ordered = [(f"bipedalwalker-v3-ddpg-e{size}-s{s}", 1000 + 5 * (i + 1))
                   for s in range(3 if size == 1 else 5) for i in range(per_run)]
        picks = sorted(np.random.default_rng(2019).choice(len(ordered), 10, replace=False))
        row = hist.sel(ensemble_size=size)
        assert list(zip(row["chosen_run"].values.tolist(),
                        row["chosen_episode"].values.tolist())) == [ordered[i] for i in picks]
        assert int(row["available"]) == len(ordered) and int(row["drawn"]) == 10
        # the histogram is over every step of exactly those ten (kept as float32)
        steps = np.concatenate([rewards_of(size, int(r[-1]), e) for r, e in
                                (ordered[i] for i in picks)]).astype(np.float32)
        assert np.array_equal(row["count"].values, np.histogram(steps, hist["edge"].values)[0])
    assert dp.reward_panel_title(hist, 5).startswith("N_e = 5: 10 of 25 solutions after "
                                                     "episode 1000\n400 steps")
    other = td.reward_histograms(curves, seed=3)
    assert not np.array_equal(other["chosen_episode"].values, hist["chosen_episode"].values) \
        or not np.array_equal(other["chosen_run"].values, hist["chosen_run"].values)


def test_volatility_plot_writes_figures_4a_4b_5(runs, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["plot", str(runs), "--out", str(out), "--no-progress", "--smooth", "1",
                 "--solutions-after", "10"]) == 0
    printed = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == [
        "fig4a.png", "fig4b.png", "fig5.png", "forgetting.md", "forgetting.png", "runs.png"]
    for name in ("fig4a.png", "fig4b.png", "fig5.png"):
        assert f"  {name}" in printed
    assert "Figure 4a, bipedal walker (BipedalWalker-v3): mean evaluation return" in printed
    assert ("Figure 5: N_e = 3 solutions bipedalwalker-v3-ddpg-e3-s0 episode 15, "
            "bipedalwalker-v3-ddpg-e3-s0 episode 20, bipedalwalker-v3-ddpg-e3-s1 episode 20 "
            "(after episode 10, drawn with default_rng(2019))") in printed
    assert "N_e = 1 has 1 solution(s) after episode 10, fewer than 10: all are shown" in printed
    # the default threshold: nothing of these short runs counts, and the figure says so
    assert main(["plot", str(runs), "--out", str(tmp_path / "late"), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "Figure 5: N_e = 1 has no solution after episode 1000" in printed
    drawn = draw_training_figures(runs)  # what `volatility analyze` calls, with the defaults
    fig5 = drawn.figures["fig5.png"]
    titles = [ax.get_title() for ax in fig5.axes]
    assert titles == ["N_e = 1: no solution after episode 1000",
                      "N_e = 3: no solution after episode 1000"]
    assert "no solution after\nepisode 1000" in [t.get_text() for t in fig5.axes[0].texts]


def test_plot_options_and_refusals(runs, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["plot", "--help"])
    assert "--solutions-after EPISODES" in capsys.readouterr().out
    assert main(["plot", str(runs), "--out", str(tmp_path / "x"), "--solutions-after",
                 "-1"]) == 2
    assert "--solutions-after must be 0 or more" in capsys.readouterr().err
    swingup = runs / "swingup-other-e1-s0"  # a run of another learner in the same folder
    swingup.mkdir()
    line = json.dumps({"episode": 1, "step": 10, "return": 5.0}) + "\n"
    (swingup / "evaluation.jsonl").write_text(line)
    (swingup / "run.json").write_text(json.dumps({
        "format": "crowd-volatility-run", "format_version": 1, "algorithm": "crowdq",
        "task": "swingup", "seed": 0, "ensemble_size": 1, "status": "complete",
        "complete_updates": 1, "config": {"solved_threshold": 1800.0}, "network": {},
        "counts": {"evaluations": 1, "evaluation_bytes": len(line)}}))
    assert main(["plot", str(runs), "--out", str(tmp_path / "mix"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "mix 4 run(s) with the episodes figures" in err and "with 1 other(s) (steps)" in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "mix").exists()


def test_solved_comes_from_the_records_or_the_threshold(tmp_path):
    """A record's `solved` counts; without it, the return against config.solved_threshold
    (else the task's evaluation.solved_threshold)."""
    root = tmp_path / "flags"
    write_run(root, 2, 0, [record(2, 0, 5, 310.0, solved=False), record(2, 0, 10, 200.0)])
    plain = [{k: v for k, v in record(2, 1, e, r).items() if k != "solved"}
             for e, r in ((5, 100.0), (10, 305.0))]
    write_run(root, 2, 1, plain, threshold=None)
    curves = td.episode_curves(root, solutions_after=0)
    assert curves["first_solve_episode"].values.tolist() == [-1, 10]
    assert curves["solved_threshold"].values.tolist() == [300.0, 300.0]
    assert curves["solution_episode"].values.tolist() == [10]


def test_the_figures_are_chosen_by_what_the_records_hold_not_the_algorithm(tmp_path, capsys):
    """A learner of another name whose evaluations hold episodes and their rewards gets Figures
    4a, 4b and 5; a run called DDPG whose records hold no rewards gets the step figures."""
    other = tmp_path / "other"
    for seed in (0, 1):
        run = write_run(other, 2, seed, [record(2, seed, e, 100.0 * e) for e in EPISODES])
        meta = json.loads((run / "run.json").read_text())
        meta.update(algorithm="my-own-learner", decision_model={"kind": "mlp"},
                    action_space={"kind": "discrete", "values": [0.0, 1.0]})
        (run / "run.json").write_text(json.dumps(meta))
    assert figure_set(other) is FIGURE_SETS[0] and FIGURE_SETS[0].name == "episodes"
    assert main(["plot", str(other), "--out", str(tmp_path / "a"), "--no-progress",
                 "--solutions-after", "0"]) == 0
    assert {"fig4a.png", "fig4b.png", "fig5.png"} <= {p.name for p in (tmp_path / "a").iterdir()}
    plain = tmp_path / "plain"
    for seed in (0, 1):  # algorithm "ddpg", decision model "ddpg", but no rewards recorded
        write_run(plain, 2, seed, [{k: v for k, v in record(2, seed, e, 10.0 * e).items()
                                    if k != "rewards"} for e in EPISODES])
    write_run(plain, 3, 0, [])  # no evaluation yet: goes with the others
    assert figure_set(plain).name == "steps"
    assert main(["plot", str(plain), "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    capsys.readouterr()
    assert {"fig1a.png", "fig1b.png", "fig2.png"} <= {p.name for p in (tmp_path / "b").iterdir()}
