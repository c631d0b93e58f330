"""The sweep benchmark's bookkeeping: steal accounting and pooling over ABBA rounds."""

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_sweep.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_sweep", _PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_steal_is_the_share_of_all_cpu_time_between_two_readings(bench):
    # user nice system idle iowait irq softirq steal guest guest_nice
    before = [100, 0, 20, 500, 0, 0, 0, 10, 7, 0]
    after = [250, 0, 40, 550, 0, 0, 0, 60, 9, 0]  # 150 + 20 + 50 + 50 ticks: 50 of 270 stolen
    assert bench.steal_percent(before, after) == pytest.approx(18.5)
    assert bench.steal_percent(before, before) is None  # no time passed
    assert bench.steal_percent(None, after) is None
    assert bench.steal_percent([1, 2, 3], [4, 5, 6]) is None  # a kernel without a steal column


def test_cpu_times_reads_this_machine_or_says_none(bench):
    ticks = bench.cpu_times()
    assert ticks is None or (len(ticks) >= 4 and all(t >= 0 for t in ticks))


def test_pooled_sums_each_commits_walls_over_complete_rounds_only(bench):
    runs = {"baseline cold": {"wall_s": 600.0, "round": 1}, "change cold": {"wall_s": 400.0, "round": 1},
            "change cold #2": {"wall_s": 300.0, "round": 2}, "baseline cold #2": {"wall_s": 450.0, "round": 2},
            "baseline cold #3": {"wall_s": 999.0, "round": 3},  # its change arm never ran: left out
            "quickstart change": {"wall_s": 50.0}}
    got = bench.pooled(runs, ["cold", "warm"])
    assert set(got) == {"cold"}
    assert got["cold"]["baseline_s"] == 1050.0 and got["cold"]["change_s"] == 700.0
    assert got["cold"]["speedup"] == pytest.approx(1.5)
    assert got["cold"]["rounds"] == pytest.approx([1.5, 1.5])


def test_rounds_alternate_the_commits_order_and_change_first_reverses_it(bench):
    revs = {"baseline": "b", "change": "c"}
    labels = lambda round_, first=False: [label for label, _ in bench.arm_order(revs, round_, first)]
    assert [labels(r) for r in range(3)] == [["baseline", "change"], ["change", "baseline"], ["baseline", "change"]]
    assert [labels(r, True) for r in range(2)] == [["change", "baseline"], ["baseline", "change"]]
