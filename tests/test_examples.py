"""Every example runs (in its quick mode) and prints its result, and the result is right."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("[0-9][0-9]_*.py"))


def test_examples_are_numbered_and_present():
    names = [p.name for p in EXAMPLES]
    assert len(names) >= 4
    assert [n[:2] for n in names] == [f"{i:02d}" for i in range(1, len(names) + 1)]


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs(path, tmp_path):
    args = [sys.executable, str(path), "--quick"]
    if "--out" in path.read_text():
        args += ["--out", str(tmp_path / "out")]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip(), "an example must print its result"
    check = RESULTS.get(path.stem[:2])
    assert check is not None, f"{path.name}: no result check in tests/test_examples.py"
    check(proc.stdout)


def _numbers(pattern, text):
    m = re.search(pattern, text)
    assert m, f"no line matching {pattern!r} in:\n{text}"
    return [float(x) for x in m.groups()]


def _check_unwrap(out):
    (covered,) = _numbers(r"(\d+\.\d)% covered", out)
    assert covered > 40  # the face fills the reference layout
    assert "face.shape.exr" in out and "face.texture.exr" in out and "face.preview.png" in out


def _check_coope(out):
    cx, cy, r = _numbers(r"circle: centre \[\s*(\S+)\s+(\S+)\].*?radius (\S+)", out)
    assert abs(cx - 12) < 1 and abs(cy + 4) < 1 and abs(r - 85) < 0.5
    sx, sy, sz, sr = _numbers(r"sphere: centre \[\s*(\S+)\s+(\S+)\s+(\S+)\].*?radius (\S+)", out)
    assert abs(sx - 1) < 0.5 and abs(sy - 2) < 0.5 and abs(sz - 3) < 0.5 and abs(sr - 90) < 0.5
    (deg,) = _numbers(r"rotation error vs ground truth (\S+) deg", out)
    assert deg < 1.0


def _check_build(out):
    mean, median, p95 = _numbers(r"correspondence error: mean (\S+) mm, median (\S+) mm, 95th pct (\S+) mm", out)
    assert mean < 1.5 and median < mean * 1.5 and p95 < 4.0  # 4 synthetic people at 256²


def _check_fit(out):
    median, p95 = _numbers(r"surface: median (\S+) mm, 95th percentile (\S+) mm", out)
    assert median < 2.0 and p95 < 5.0


RESULTS = {"01": _check_unwrap, "02": _check_coope, "03": _check_build, "04": _check_fit}
