"""The closed-loop benchmark's loop-latency pairing (benchmarks/bench_closed_loop.py), on an arrival
record written by hand: each expected figure is worked out in the comments, not by the code."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_closed_loop.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_closed_loop", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MS = 1_000_000  # ns


def test_a_command_is_paired_with_its_vehicles_bsm_of_the_period_decided(bench):
    # BSMs: (vid, sim time, arrival ns, arrival wall, sent wall, bytes); periods 1.0 and 1.1 s
    bsms = [("a", 1.0, 1 * MS, 0, 100.0, 80), ("b", 1.0, 2 * MS, 0, 100.0, 80),
            ("a", 1.1, 101 * MS, 0, 100.1, 80), ("b", 1.1, 103.5 * MS, 0, 100.1, 80)]
    # commands: (vid, issued_at = the RSU's clock when it decided, arrival ns, arrival wall, mode)
    cmds = [("a", 1.002, 5 * MS, 100.004, "track"),     # period 1.0: 5 - 1 = 4 ms
            ("b", 1.002, 6 * MS, 100.005, "track"),     # period 1.0: 6 - 2 = 4 ms
            ("a", 1.102, 104 * MS, 100.104, "track"),   # period 1.1: 104 - 101 = 3 ms
            ("b", 1.102, 103 * MS, 100.104, "track"),   # period 1.1, but b's BSM came at 103.5: unmatched
            ("a", 1.05, 102 * MS, 100.1, "track")]      # dated before 1.1: period 1.0, 102 - 1 = 101 ms
    L = bench.loop_latency({"bsms": bsms, "cmds": cmds}, None, (0.0, 2.0))
    assert L["commands"] == 5 and L["commands_unmatched"] == 1
    assert L["loop_ms"]["n"] == 4 and L["loop_ms"]["max"] == pytest.approx(101.0)
    assert L["loop_ms"]["mean"] == pytest.approx((4 + 4 + 3 + 101) / 4, abs=1e-3)
