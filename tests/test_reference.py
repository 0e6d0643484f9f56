"""The shipped reference registry regenerates its report on this CPU, with the same numbers."""

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
REF = ROOT / "results" / "reference" / "quick-h100"


@pytest.mark.skipif(not (REF / "registry.sqlite").is_file(), reason="no reference registry shipped")
def test_reference_ships_again_and_regenerates_its_report(tmp_path):
    """Ship the reference again, as tools/ship_reference.py ships a new one, and compare the report."""
    work = tmp_path / "ref"  # never write into the repo
    # --max-mb 10: the policies (15 MB) do not fit, so only each group's median seed keeps its own
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "ship_reference.py"), str(REF), str(work),
                        "--suite", str(REF / "suite.toml"), "--max-mb", "10"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "median seed of each group only" in r.stdout
    kept = sorted(p.name for p in (work / "runs").iterdir())
    assert 0 < len(kept) < len(list((REF / "runs").iterdir()))
    assert not list((work / "runs").glob("*/checkpoints/*/state"))  # policies only
    assert (work / "suite.toml").read_text() == (REF / "suite.toml").read_text()
    report = work / "report"
    assert (report / "index.html").is_file()
    for n in range(3, 9):
        assert (report / f"fig{n}_PendulumSwingup.png").is_file()
    for n in range(2, 6):
        pd.testing.assert_frame_equal(pd.read_csv(report / f"table{n}.csv"), pd.read_csv(REF / "report" / f"table{n}.csv"))
    cells = pd.read_csv(report / "cells.csv")
    ppo = cells[(cells.method == "ppo") & (cells.attack == "none") & (cells.mass_scale == 1) & (cells.damping_scale == 1)]
    assert round(float(ppo["mean"].iloc[0]), 2) == 481.25  # the number quoted in results/reference/README.md


def test_ship_reference_refuses_a_missing_registry(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "ship_reference.py"), str(tmp_path / "nope"),
                        str(tmp_path / "dest"), "--suite", str(ROOT / "suites" / "quick.toml")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no registry" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "dest").exists()
