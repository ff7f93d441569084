"""The `volatility` command: help, version, and a tiny run of the demo."""

import subprocess
import sys
from pathlib import Path

from volatility import __version__
from volatility.cli.demo import run_demo


def run_cli(*args: str) -> subprocess.CompletedProcess:
    code = "import sys; from volatility.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=120)


def test_help_lists_the_subcommands_and_version_prints():
    out = run_cli("--help")
    assert out.returncode == 0
    for command in ("train", "summary", "analyze", "plot", "movie", "demo"):
        assert command in out.stdout
    version = run_cli("--version")
    assert version.returncode == 0 and __version__ in version.stdout
    train_help = run_cli("train", "--help")
    for option in ("--ensemble-size", "--seeds", "--resume", "--scg-iterations", "--restitution",
                   "--threads", "--device", "--force"):
        assert option in train_help.stdout


def test_unknown_option_is_a_usage_error():
    out = run_cli("train", "swingup", "--no-such-option")
    assert out.returncode == 2 and "Traceback" not in out.stderr


def test_demo_runs_end_to_end_on_tiny_settings(tmp_path, capsys):
    import imageio.v2 as imageio

    from volatility.report.page import referenced_files

    page = run_demo(tmp_path, carts=2, steps=60, train_steps=2000, seeds=(0, 1), sizes=(1, 3),
                    movie_steps=5, window="all", grid="theta=-pi:pi:16,theta_dot=-10:10:12",
                    progress=False)
    out = capsys.readouterr().out
    assert "reference controller" in out and "N_e = 3" in out and str(page) in out
    assert (tmp_path / "swingup.png").is_file()
    runs = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert runs == ["swingup-crowdq-e1-s0", "swingup-crowdq-e1-s1", "swingup-crowdq-e3-s0",
                    "swingup-crowdq-e3-s1"]
    analysis = tmp_path / "analysis"
    for name in ("volatility.nc", "fig1a.png", "fig2.png", "fig6d.png", "fig7b.png"):
        assert (analysis / name).is_file()
    movie = analysis / "movie-swingup-crowdq-e1-s0-vs-swingup-crowdq-e3-s0.mp4"
    reader = imageio.get_reader(str(movie), format="FFMPEG")
    assert reader.count_frames() == 5
    reader.close()
    shown = referenced_files(page.read_text(encoding="utf-8"))
    assert movie.name in shown and "fig1a.png" in shown
    assert all((analysis / name).is_file() for name in shown)

    # A second demo reuses the complete runs instead of training them again.
    before = (tmp_path / "runs" / runs[0] / "run.json").read_text()
    run_demo(tmp_path, carts=2, steps=60, train_steps=2000, seeds=(0, 1), sizes=(1, 3),
             movie_steps=2, window="all", grid="theta=-pi:pi:16,theta_dot=-10:10:12",
             progress=False)
    assert (tmp_path / "runs" / runs[0] / "run.json").read_text() == before


def test_the_demo_is_described_the_same_everywhere():
    """README, ``demo --help`` and the demo's own defaults state one truth (seeds, sizes, steps)."""
    from volatility.cli import demo
    from volatility.cli.main import build_parser

    assert list(demo.SEEDS) == [0, 1, 2, 3] and demo.TRAIN_STEPS == 200_000
    assert tuple(demo.SIZES) == (1, 10)
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["demo"]
    assert sub.get_default("steps") == demo.TRAIN_STEPS and sub.get_default("seeds") == ["0-3"]
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    intro = readme[: readme.index("Run the tests")]
    for text in (intro, sub.description, demo.__doc__):
        flat = " ".join(text.split())
        assert "2e5" in flat and "0-3" in flat and "N_e = 10" in flat, flat[:300]
        assert "about 5 minutes" in flat, flat[:300]


def test_a_malformed_command_line_is_one_line():
    for argv in (["movie", "RUN", "--steps", "1e8"], ["train", "swingup", "--bogus"],
                 ["nosuch"], ["analyze"]):
        done = subprocess.run([sys.executable, "-m", "volatility", *argv], capture_output=True,
                              text=True, timeout=60)
        err = done.stderr.strip()
        assert done.returncode == 2 and len(err.splitlines()) == 1, (argv, err)
        assert "error:" in err and "--help" in err and "usage:" not in err, err
