"""The shipped reference registry regenerates its report on this CPU, with the same numbers."""

from pathlib import Path

import pandas as pd
import pytest

REF = Path(__file__).resolve().parents[1] / "results" / "reference" / "quick-h100"


@pytest.mark.skipif(not (REF / "registry.sqlite").is_file(), reason="no reference registry shipped")
def test_reference_report_regenerates(tmp_path):
    import shutil

    from asabench.report.build import build_report
    from asabench.suites import load_suite

    work = tmp_path / "ref"
    shutil.copytree(REF, work, ignore=shutil.ignore_patterns("report"))  # never write into the repo
    suite = load_suite(REF / "suite.toml")  # the suite as it was when the reference was run
    manifest = build_report(work, tmp_path / "report", suite.name, suite.table_budget)
    assert Path(manifest["index"]).is_file()
    for n in range(3, 9):
        assert (tmp_path / "report" / f"fig{n}_PendulumSwingup.png").is_file()
    ours = pd.read_csv(tmp_path / "report" / "table2.csv")
    shipped = pd.read_csv(REF / "report" / "table2.csv")
    pd.testing.assert_frame_equal(ours, shipped)
    cells = pd.read_csv(tmp_path / "report" / "cells.csv")
    ppo = cells[(cells.method == "ppo") & (cells.attack == "none") & (cells.mass_scale == 1) & (cells.damping_scale == 1)]
    assert round(float(ppo["mean"].iloc[0]), 2) == 481.25  # the number quoted in results/reference/README.md
