"""The benchmark runner: discovers bench_*.py, survives a failing one, writes combined JSON."""

import json
import textwrap

import pytest

from benchmarks import runner
from contactjax import cli

GOOD = textwrap.dedent('''
    import sys
    from benchmarks import _common as C
    def main(argv=None):
        args = C.parser("good").parse_args(argv)
        return C.report("good", [{"size": args.size, "value": 42.0}], args.out, notes=["n"])
    if __name__ == "__main__":
        main()
''')
BAD = "raise RuntimeError('boom from a broken benchmark')\n"


@pytest.fixture()
def bench_dir(tmp_path):
    (tmp_path / "bench_good.py").write_text(GOOD)
    (tmp_path / "bench_bad.py").write_text(BAD)
    (tmp_path / "helper.py").write_text("x = 1\n")  # not a benchmark
    return tmp_path


def test_runner_reports_failures_and_keeps_going(bench_dir, tmp_path, capsys):
    out = tmp_path / "all.json"
    res = runner.run_all(size="small", out=out, bench_dir=bench_dir)
    assert [r["benchmark"] for r in res["results"]] == ["bad", "good"]
    assert res["failed"] == ["bad"]
    good = res["results"][1]
    assert good["ok"] and good["rows"] == [{"size": "small", "value": 42.0}]
    bad = res["results"][0]
    assert "exit status" in bad["error"] and any("boom" in line for line in bad["output_tail"])
    saved = json.loads(out.read_text())
    assert saved["failed"] == ["bad"] and "device" in saved["env"]
    printed = capsys.readouterr().out
    assert "FAILED" in printed and "42" in printed


def test_runner_only_and_bad_names(bench_dir):
    res = runner.run_all(only=["good"], size="small", bench_dir=bench_dir)
    assert [r["benchmark"] for r in res["results"]] == ["good"] and not res["failed"]
    with pytest.raises(ValueError, match="unknown benchmark"):
        runner.run_all(only=["nope"], bench_dir=bench_dir)
    assert "sim" in runner.available()


def test_cli_bench_rejects_unknown_name(capsys):
    assert cli.main(["bench", "--only", "nope"]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("contactjax: error:") and "unknown benchmark" in err


def test_bench_objects_by_name():
    from benchmarks import _common as C

    objs = C.object_configs("box, T,T-mesh")
    assert list(objs) == ["box", "T", "T-mesh"]
    assert objs["T"].kind == "compound" and objs["T"].shape == "T"
    assert [p.kind for p in objs["T-mesh"].layout] == ["mesh", "mesh"]
    with pytest.raises(ValueError, match="--objects 'box,Z'"):
        C.object_configs("box,Z")
    with pytest.raises(ValueError, match="--objects ''"):
        C.object_configs("")
