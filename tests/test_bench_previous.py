"""bench_train's comparison with earlier measurements: the newest matching row of a device."""

import json

from benchmarks.bench_train import previous_rows

ROW = {"model": "residual", "runs": 1, "batch": 256, "K": 3, "H": 40, "hw": 64,
       "recon_every": 8, "step_ms": 50.0}


def _report(path, device, date, rows):
    path.write_text(json.dumps({"env": {"device": device, "date": date}, "rows": rows}))
    return path


def test_the_newest_row_of_the_same_shapes_and_device_is_found(tmp_path):
    files = [
        _report(tmp_path / "a.json", "H100", "2026-12-13", [{**ROW, "step_ms": 63.0}]),
        _report(tmp_path / "b.json", "H100", "2026-12-15", [{**ROW, "step_ms": 40.0},
                                                             {**ROW, "H": 20, "step_ms": 9.0}]),
        _report(tmp_path / "c.json", "H200", "2026-12-16", [{**ROW, "step_ms": 30.0}]),
        _report(tmp_path / "d.json", "H100", "2026-12-17", [{**ROW, "batch": 1024,
                                                             "step_ms": 99.0}]),
    ]
    (tmp_path / "broken.json").write_text("{not json")
    files.append(tmp_path / "broken.json")
    blackbox = {**ROW, "model": "blackbox"}
    got = previous_rows([ROW, blackbox, {**ROW, "H": 20}], "H100", files)
    assert got[0]["step_ms"] == 40.0 and got[0]["date"] == "2026-12-15"
    assert got[1] is None
    assert got[2]["step_ms"] == 9.0


def test_a_row_without_runs_counts_as_one_run(tmp_path):
    old = {k: v for k, v in ROW.items() if k != "runs"}
    f = _report(tmp_path / "old.json", "H100", "2026-12-13", [old])
    assert previous_rows([ROW], "H100", [f])[0]["step_ms"] == 50.0
    assert previous_rows([{**ROW, "runs": 3}], "H100", [f]) == [None]
