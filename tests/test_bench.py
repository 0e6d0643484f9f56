"""The speed harness end to end on the CPU: one task, ppo and asa, 1 and 2 seeds, a tiny eval grid.

brax is left out (its compile alone takes most of a minute here); it is checked by hand, see
benchmarks/README.md. The configuration is the 'cpu' scale with the engine tests' tiny shape on
top, so the compiled programs are shared with tests/test_train.py (in-process and through the
persistent compilation cache that conftest.py configures).
"""

from __future__ import annotations

import math

import pandas as pd
import pytest

from conftest import TINY


@pytest.mark.slow
def test_bench_cpu_rows_ratios_and_files(tmp_path):
    import jax

    from asabench import bench

    overrides = {k: v for k, v in TINY.items() if k != "env"}
    # Keep conftest's persistent cache when there is one (the `cache` row then reuses it);
    # otherwise give the run its own directory so that the `cache` row has one.
    cache_dir = None if jax.config.jax_compilation_cache_dir else tmp_path / "jax-cache"
    lines: list[str] = []
    df = bench.run_bench(
        ["PendulumSwingup"], ["ppo", "asa"], "cpu", tmp_path / "results", seeds_list=(1, 2),
        include_brax=False, include_eval=True, log=lines.append, cache_dir=cache_dir,
        grid_size=2, grid_episodes=2, grid_seeds=2, overrides=overrides, tag="test",
        effort={"min_iters": 2, "min_seconds": 0.0, "max_iters": 2, "floor_min_seconds": 0.0,
                "rounds": 3, "round_seconds": 0.2},
        command_line="pytest tests/test_bench.py")

    assert list(df["row"]) == ["floor (random actions)", "ours ppo", "ours asa", "asa x2 seeds",
                               "eval grid 2x2 (asa)", "cache hit: asa iterate", "interleaved ppo",
                               "interleaved asa"], df[["row", "error"]]
    assert (df["error"] == "").all(), df[["row", "error"]].to_string()
    measured = df[df["part"] != "cache"]
    for _, r in measured.iterrows():
        assert math.isfinite(r["env_steps_per_s"]) and r["env_steps_per_s"] > 0, r["row"]
        if r["part"] == "interleaved":  # no compile of its own: the programs are the ours rows'
            assert math.isnan(r["compile_s"]), r["row"]
        elif r["part"] in ("ours", "seeds"):  # the first call less a steady one, floored at 0 when cached
            assert 0 <= r["compile_s"] <= r["first_call_s"], r["row"]
        else:  # timed apart from any execution
            assert math.isfinite(r["compile_s"]) and r["compile_s"] > 0, r["row"]
    by_row = df.set_index("row")
    for row, col in (("ours asa", "vs_ppo"), ("asa x2 seeds", "vs_1seed"), ("ours ppo", "vs_floor")):
        v = by_row.loc[row, col]
        assert math.isfinite(v) and v > 0, (row, col, v)
    assert math.isnan(by_row.loc["ours ppo", "vs_brax"])  # no brax row
    # The interleaved ratio is the median of per-round ratios, recomputed here from the rounds.
    asa_r, ppo_r = ([float(x) for x in by_row.loc[f"interleaved {m}", "round_sps"].split(";")] for m in ("asa", "ppo"))
    assert len(asa_r) == len(ppo_r) == 3
    assert by_row.loc["interleaved asa", "vs_ppo"] == pytest.approx(sorted(a / b for a, b in zip(asa_r, ppo_r))[1])
    assert by_row.loc["interleaved asa", "env_steps_per_s"] == pytest.approx(sorted(asa_r)[1])
    assert math.isnan(by_row.loc["interleaved ppo", "vs_ppo"])
    assert by_row.loc["cache hit: asa iterate", "compile_s"] >= 0
    assert by_row.loc["asa x2 seeds", "env_steps"] == 2 * 2 * bench.bench_config(
        "PendulumSwingup", "asa", "cpu", overrides).env_steps_per_iteration

    md = tmp_path / "results" / df.attrs["md_path"].split("/")[-1]
    csv = tmp_path / "results" / df.attrs["csv_path"].split("/")[-1]
    assert md.is_file() and csv.is_file()
    assert md.name.endswith("-test.md")
    text = md.read_text()
    assert "jax " in text and "playground" in text and "pytest tests/test_bench.py" in text
    assert text.count("| PendulumSwingup |") == len(df)
    assert "## Targets" in text
    back = pd.read_csv(csv)
    assert list(back["row"]) == list(df["row"])
    # Every CSV row names its device and commit, the same as the .md's header says.
    device = next(ln[len("- device: "):] for ln in text.splitlines() if ln.startswith("- device: "))
    commit = next(ln[len("- commit: "):] for ln in text.splitlines() if ln.startswith("- commit: "))
    assert set(back["device"]) == {device} and "cpu" in device.lower()
    assert set(back["commit"].astype(str)) == {commit} and commit
    assert any("ours asa: start" in ln for ln in lines)
