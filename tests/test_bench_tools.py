"""The benchmark's helpers: the compile table (cold vs cache hit) and the trace summary."""

import pandas as pd
import pytest

from asabench.bench_compile import compile_table, write_compile_report
from asabench.profiling import summarize_trace


def _csv(path, rows):
    cols = ["task", "row", "compile_s", "cache", "error"]
    pd.DataFrame(rows, columns=cols).to_csv(path, index=False)
    return path


def test_compile_table_pairs_rows_and_skips_errors(tmp_path):
    w1 = _csv(tmp_path / "w1.csv", [("T", "ours ppo", 30.0, "miss", None)])
    w2 = _csv(tmp_path / "w2.csv", [("T", "ours asa", 40.0, "miss", None), ("T", "brax ppo", 9.0, "", "boom")])
    main = _csv(tmp_path / "m.csv", [("T", "ours ppo", 3.0, "hit", None), ("T", "ours asa", 8.0, "hit", None),
                                     ("T", "brax ppo", 20.0, "miss", None)])
    df = compile_table([w1, w2], main)
    assert list(df["row"]) == ["ours ppo", "ours asa"]  # the failed warm-up row has no pair
    assert df["saved_s"].tolist() == pytest.approx([27.0, 32.0])
    assert df["speedup"].tolist() == pytest.approx([10.0, 5.0])
    md = write_compile_report([w1, w2], main, tmp_path / "c.md", jobs=4).read_text()
    assert "saved 59s" in md and "4 at a time" in md


def test_summarize_trace_unions_overlapping_kernels_on_device_only():
    ev = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}},
        {"ph": "X", "pid": 1, "name": "host_work", "ts": 0, "dur": 1000},
        {"ph": "X", "pid": 2, "name": "fusion.1", "ts": 10, "dur": 10},
        {"ph": "X", "pid": 2, "name": "fusion.22", "ts": 15, "dur": 10},   # overlaps [15, 20)
        {"ph": "X", "pid": 2, "name": "gemm", "ts": 100, "dur": 50},
    ]
    s = summarize_trace({"traceEvents": ev})
    assert s["kernels"] == 3
    assert s["busy_us"] == pytest.approx(15 + 50)      # [10, 25) and [100, 150)
    assert s["span_us"] == pytest.approx(140)
    assert s["top"][0] == ("gemm", 50.0, 1)
    assert s["top"][1] == ("fusion", 20.0, 2)


def test_max_return_is_the_episode_length_of_the_task():
    import json

    from asabench.report.common import MAX_RETURN, max_return

    runs = pd.DataFrame({"kind": ["train", "train", "attack"], "task": ["CartpoleBalance", "Other", "CartpoleBalance"],
                         "config_json": [json.dumps({"episode_length": 200}), json.dumps({"episode_length": 1000}),
                                         json.dumps({"episode_length": 5000})]})
    assert max_return(runs, "CartpoleBalance") == 200.0  # attack runs do not count
    assert max_return(runs, "Missing") == MAX_RETURN
    assert max_return(None, "CartpoleBalance") == MAX_RETURN


def test_tools_answer_bad_input_with_one_line_and_exit_2(tmp_path, capsys):
    from asabench import bench_compile, profiling

    assert bench_compile.main(["--warm", str(tmp_path / "none.csv"), "--main", str(tmp_path / "m.csv"),
                               "--out", str(tmp_path / "o.md")]) == 2
    assert profiling.main(["--task", "NoSuchTask", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "none.csv" in err[0] and "NoSuchTask" in err[1]
