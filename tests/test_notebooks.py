"""The notebooks run top to bottom on tiny real runs and draw what they promise.

Each notebook is executed by a fresh ``python3`` kernel in ``notebooks/`` (so relative paths
behave as in Jupyter), with ``VOLATILITY_RUNS`` pointing at runs trained here: N_e = 1 and 3,
seeds 0 and 1, 7 updates each, every evaluation 'solving' (as in ``tests/test_cli_analyze.py``).
The notebooks are stored without outputs; the executed copies stay in memory.
"""

import base64
import json
import os
import re
import shutil
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")



NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
TIMEOUT = 300  # seconds per cell; a whole notebook takes 10-20 s here
PNG = b"\x89PNG\r\n\x1a\n"


def execute(name: str, runs: Path) -> tuple:
    """Run ``notebooks/<name>`` top to bottom; return the executed notebook and its seconds."""
    path = NOTEBOOKS / name
    notebook = nbformat.read(path, as_version=4)
    before = sorted(p.name for p in NOTEBOOKS.iterdir())
    # The kernel's environment: this one, the runs, and every size analysed (no subset).
    env = {**os.environ, "VOLATILITY_RUNS": str(runs), "VOLATILITY_ONLY_ENDS": "0"}
    client = nbclient.NotebookClient(notebook, timeout=TIMEOUT, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    start = time.perf_counter()
    client.execute(env=env)  # raises CellExecutionError, naming the cell, on an error
    seconds = time.perf_counter() - start
    assert sorted(p.name for p in NOTEBOOKS.iterdir()) == before, "it wrote into notebooks/"
    return notebook, seconds


def outputs(notebook) -> list:
    return [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]


def pngs(notebook) -> list[bytes]:
    return [base64.b64decode(o["data"]["image/png"]) for o in outputs(notebook)
            if "image/png" in o.get("data", {})]


def text(notebook) -> str:
    parts = []
    for o in outputs(notebook):
        if o.output_type == "stream":
            parts.append(o.text)
        elif "text/plain" in o.get("data", {}):
            parts.append(o["data"]["text/plain"])
    return "\n".join(parts)


def videos(notebook) -> list[str]:
    return [o["data"]["text/html"] for o in outputs(notebook)
            if "<video" in o.get("data", {}).get("text/html", "")]


@pytest.mark.parametrize("name", ["01_explore_a_run.ipynb", "02_figures_1_to_9.ipynb",
                                  "03_pixels.ipynb", "04_sb3.ipynb"])
def test_notebooks_are_saved_without_outputs(name):
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(notebook)
    code = [c for c in notebook.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code)
    first = code[0].source
    assert "RUNS = " in first and "VOLATILITY_RUNS" in first  # the one place to choose runs


def test_explore_a_run(runs):
    notebook, seconds = execute("01_explore_a_run.ipynb", runs)
    assert seconds < 60, f"took {seconds:.0f} s"
    out = runs / "analysis" / "notebooks"
    movie = out / "decisions-swingup-crowdq-e3-s0.mp4"
    assert movie.is_file() and movie.stat().st_size > 1000
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary file left
    images = pngs(notebook)
    assert len(images) >= 9 and all(image.startswith(PNG) for image in images)
    [video] = videos(notebook)
    assert "base64," in video  # embedded, so the executed notebook plays anywhere
    printed = text(notebook)
    assert "swingup-crowdq-e3-s0" in printed
    assert "window 'all'" in printed  # 600-step runs have no 'solved' window (from step 1e5)
    assert "(30, " in printed and ", 3) uint8" in printed  # the frames of vol.movie_frames


def test_figures_1_to_9(runs):
    notebook, seconds = execute("02_figures_1_to_9.ipynb", runs)
    assert seconds < 60, f"took {seconds:.0f} s"
    out = runs / "analysis" / "notebooks"
    movie = out / "fig8-9-swingup-crowdq-e1-s0-vs-swingup-crowdq-e3-s0.mp4"
    assert movie.is_file() and movie.stat().st_size > 1000
    assert (out / "volatility-all-all-sizes-32x32.nc").is_file()
    # 1a, 1b, 2, forgetting, 6a, 6b, 6c, 6d, 7a, 7b, churn, frames of 8/9
    images = pngs(notebook)
    assert len(images) >= 12 and all(image.startswith(PNG) for image in images)
    assert len(videos(notebook)) == 1
    printed = text(notebook)
    assert "N_e = 1 and N_e = 3 for the single-size figures" in printed
    assert "| N_e |" in "\n".join(o["data"].get("text/markdown", "") for o in outputs(notebook)
                                  if "data" in o)  # the forgetting table
    assert "seed 0: swingup-crowdq-e1-s0 beside swingup-crowdq-e3-s0" in printed
    assert "saved " in printed  # a fresh analysis; the second run of the notebook reuses it


def test_sb3(tmp_path, monkeypatch):
    """A real SB3 DQN training recorded by agents.sb3.RecordRun, then the xarray analysis."""
    pytest.importorskip("stable_baselines3")
    monkeypatch.setenv("VOLATILITY_SB3_STEPS", "3000")  # a short training: 500 gradient steps
    notebook, seconds = execute("04_sb3.ipynb", tmp_path)
    assert seconds < 60, f"took {seconds:.0f} s"
    run = tmp_path / "sb3-notebook" / "cartpole-v1-sb3-dqn-e1-s0"
    assert json.loads((run / "run.json").read_text())["status"] == "complete"
    images = pngs(notebook)
    assert len(images) >= 6 and all(image.startswith(PNG) for image in images)
    printed = text(notebook)
    # Q read back is SB3's, to float32 rounding (the last bits depend on the vector kernels
    # torch picks for the processor: 0.0 on AVX-512, 9.5e-7 on an AVX2 machine)
    found = re.search(r"largest difference from model\.q_net: (\S+)", printed)
    assert found and float(found.group(1)) <= 1e-5, printed[:300]
    assert "500 update pairs; highest change fraction" in printed


# --- the pixel notebook -----------------------------------------------------------------------


def test_the_pixel_notebook_is_saved_empty_and_runs(pixel_runs, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    folder = Path(__file__).resolve().parents[1] / "notebooks"
    notebook = nbformat.read(folder / "03_pixels.ipynb", as_version=4)
    nbformat.validate(notebook)
    code = [c for c in notebook.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code)
    assert "VOLATILITY_RUNS" in code[0].source
    runs = tmp_path / "runs"  # a copy: the notebook may write beside the runs
    shutil.copytree(pixel_runs, runs)
    client = nbclient.NotebookClient(notebook, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(folder)}})
    client.execute(env={**os.environ, "VOLATILITY_RUNS": str(runs),
                        "VOLATILITY_MOVIE_STEPS": "2"})
    outputs = [o for c in notebook.cells if c.cell_type == "code" for o in c.outputs]
    pngs = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(pngs) >= 4  # Figures 3, 4b, 10 and the movie's stills
    text = "".join(o.get("text", "") for o in outputs)
    assert "task 'swingup-pixels'" in text and "(2, " in text
