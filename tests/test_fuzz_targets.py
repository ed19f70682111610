"""The atheris harness's targets run without atheris (so the harness cannot rot where atheris is absent)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))

from fuzz_atheris import TARGETS, make_target, parse_stats, seed_corpus  # noqa: E402


@pytest.mark.parametrize("name", TARGETS)
def test_each_target_takes_the_seed_corpus_and_random_bytes(name, tmp_path):
    seed_corpus(tmp_path)
    one = make_target(name)
    rng = np.random.default_rng(7)
    inputs = [p.read_bytes() for p in sorted(tmp_path.iterdir())] + [rng.bytes(int(rng.integers(0, 600)))
                                                                       for _ in range(50)]
    assert len(inputs) > 50
    for data in inputs:
        one(data)  # any exception is what the fuzzer would call a crash


def test_the_framing_invariant_is_checked(monkeypatch):
    import mavswarm.shim_proxy as sp

    real = sp.split_frames
    monkeypatch.setattr(sp, "split_frames", lambda d: (real(d)[0], 0))  # a framer that forgets garbage
    one = make_target("shim_framing")
    with pytest.raises(AssertionError, match="lost bytes"):
        one(b"\x00\x01garbage")


def test_libfuzzer_stats_are_parsed():
    err = ("#2048\tpulse  cov: 120 ft: 400 corp: 30/1Kb exec/s: 1000\n#100000\tDONE   cov: 367 ft: 915 corp: 46/2Kb\n"
           "stat::number_of_executed_units: 100000\nstat::peak_rss_mb: 181\n")
    assert parse_stats(err) == {"cov_edges": 367, "features": 915, "corpus": 46, "executions": 100000,
                                "peak_rss_mb": 181}


def test_without_atheris_the_harness_says_so(tmp_path):
    code = ("import sys, runpy; sys.modules['atheris'] = None; sys.argv = ['fuzz_atheris.py', '--runs', '1'];"
            f"runpy.run_path({str(BENCH / 'fuzz_atheris.py')!r}, run_name='__main__')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "atheris is not installed" in r.stderr and "Traceback" not in r.stderr
