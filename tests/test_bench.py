"""The benchmarks run (quick mode): every row has ours, a baseline where one is defined, and a ratio.
How fast anything is, is not checked here."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_quick_mode_runs_and_writes_a_table(tmp_path):
    out = tmp_path / "bench.md"
    rust_json = tmp_path / "rust.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench.py"), "--quick", "--out", str(out),
                        "--rust-json", str(rust_json)], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    table = out.read_text()
    assert "| benchmark | ours | baseline | unit | ratio" in table
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line][1:]
    names = " ".join(rows)
    for needle in ("Rust SHWarp.sample", "Rust SHWarp.pdf", "sh_envmap.sample_direction", "render scenes/main.xml",
                   "1 thread", "single sample", "precompute", "peak RSS", "order^", "product sample_direction",
                   "product pdf_direction", "render cost per sample", "data update", "Rust ProductWarp.pdf", "load a 2048x1024 map"):
        assert needle in names, needle
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert len(cells) == 5
        float(cells[1])  # ours is a number
    data = json.loads(rust_json.read_text())
    assert data["quick"] is True and data["results"]
