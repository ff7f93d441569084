"""The `volatility` command: help, version, and a tiny run of the demo."""

import subprocess
import sys

from volatility import __version__
from volatility.demo import run_demo


def run_cli(*args: str) -> subprocess.CompletedProcess:
    code = "import sys; from volatility.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=120)


def test_help_lists_the_subcommands_and_version_prints():
    out = run_cli("--help")
    assert out.returncode == 0
    for command in ("train", "summary", "demo"):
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
    run_demo(tmp_path, carts=2, steps=60, train_steps=400)
    out = capsys.readouterr().out
    assert "reference controller" in out and "N_e = 5" in out
    assert (tmp_path / "swingup.png").is_file()
    runs = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert runs == ["swingup-crowdq-e1-s0", "swingup-crowdq-e1-s1", "swingup-crowdq-e5-s0",
                    "swingup-crowdq-e5-s1"]
    for name in ("volatility.nc", "fig6d.png", "fig7b.png"):
        assert (tmp_path / "analysis" / name).is_file()
