"""The fuzz/property harness, bounded for CI: for every run kind (swing-up crowd, pixel crowd,
DDPG, SB3 recording, s3 store) hypothesis draws damaged copies of one pristine tiny run (chunks
deleted, cut or garbled, metadata and records damaged, hostile run.json values, store keys out of
the folder, a code-running env id, junk files, symlinks out) and every reader command keeps the
contract on each: a correct result or a one-line refusal, never a traceback, never a change on
disk, never code run from data, and check agreeing with analyze and train --resume
(tests/fuzz_cases.py; benchmarks/fuzz_runs.py runs it at length).

FUZZ_EXAMPLES (default 2) sets the cases per kind."""

from __future__ import annotations

import itertools
import os
import shutil

import pytest
import torch
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

pytest.importorskip("s3fs")
pytest.importorskip("moto.server")
pytest.importorskip("stable_baselines3")

import fuzz_cases as fz  # noqa: E402

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "2"))


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield tmp_path_factory.mktemp("fuzz")
    torch.set_num_threads(threads)


@pytest.fixture(scope="module", autouse=True)
def small_figures():
    with fz.small_figures():
        yield


@pytest.fixture(scope="module")
def bucket(scratch):
    with fz.s3_server(scratch) as url:
        yield url


@pytest.fixture(scope="module")
def pristine(scratch):
    """The pristine runs of each kind, trained the first time a kind is asked for."""
    cache = {}

    def get(kind):
        if kind not in cache:
            cache[kind] = fz.as_s3(get("swingup")) if kind == "s3" else \
                fz.train_pristine(kind, scratch / "pristine")
        return cache[kind]
    return get


@pytest.mark.parametrize("kind", fz.KINDS)
def test_every_reader_keeps_the_contract_on_damaged_runs(kind, pristine, scratch, request):
    runs = pristine(kind)
    s3 = request.getfixturevalue("bucket") if kind == "s3" else None
    classes = {p.name: fz.class_strategies(p) for p in runs}  # each run: its files, run.json
    names = st.sampled_from(sorted(classes[runs[0].name]))
    numbers = itertools.count()
    cases = []

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              phases=[Phase.generate],
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(st.data())
    def one(data):
        p = data.draw(st.sampled_from(runs), label="run")
        m = data.draw(classes[p.name][data.draw(names, label="class")], label="mutation")
        n = next(numbers)
        folder = scratch / f"{kind}-case-{n}"
        try:
            cases.append(fz.run_case(p, m, folder, s3=s3, plot=n % 2 == 0, extend=n % 3 == 1))
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    one()
    assert cases, "no case ran"
    failures = [f"{command}: {fault}\n    {fz.reproduction(case, command)}"
                for case in cases for command, fault in case.failures]
    assert not failures, f"{len(failures)} contract failures in {len(cases)} cases:\n" + \
        "\n".join(failures)
