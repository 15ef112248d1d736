"""`mmbuild bench` runs end to end and prints every stage (timings are not asserted: speed is
measured by the benchmark itself, never in tests)."""

import math

from mmbuild.bench import run_bench


def test_quick_bench_prints_every_stage():
    table = run_bench(quick=True, builds=[])
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| stage")]
    stages = [r.split("|")[1].strip() for r in rows]
    for needle in ("rasterise + read back", "whole unwrap of one scan", "flow per scan per round",
                   "LB basis k=60 + all candidate functions", "pairwise map 30x30", "point-to-point",
                   "groupwise maps over 10 scans", "landmark transfer to one scan",
                   "landmark transfer to one scan by registration", "registration of 2 scans, 1 thread",
                   "registration of 2 scans, 2 thread"):
        assert any(needle in s for s in stages), f"no row for {needle!r}"
    for r in rows:
        # the cells are numbers; their size depends on the machine's load and is never asserted
        seconds, ratio = (float(x) for x in r.split("|")[4:6])
        assert math.isfinite(seconds) and math.isfinite(ratio)
        assert seconds >= 0 and ratio >= 0
