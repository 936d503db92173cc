"""Runs every benchmarks/bench_*.py, prints one combined report and writes one JSON file.

Each benchmark runs in its own Python process (`python benchmarks/bench_X.py --size S --out
TMP.json`), so a crash, an out-of-memory kill or a global JAX flag in one cannot affect the
others; a failing benchmark is reported with its exit status and the tail of its output, and the
rest still run.

    python -m benchmarks [--only sim,render] [--out FILE] [--size small|full] [--timeout S]
    contactjax bench     [--only sim,render] [--out FILE] [--size small|full]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks import _common as C

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent


def available(bench_dir: Path = HERE) -> list[str]:
    """Names of the benchmarks present: bench_<name>.py in `bench_dir` (default: this folder)."""
    return sorted(p.stem[len("bench_"):] for p in Path(bench_dir).glob("bench_*.py"))


def _run_one(name: str, size: str | None, timeout: float | None, bench_dir: Path
             ) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"{name}.json"
        cmd = [sys.executable, str(Path(bench_dir) / f"bench_{name}.py"), "--out", str(out)]
        if size:
            cmd += ["--size", size]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
        t0 = time.perf_counter()
        tail: list[str] = []
        try:
            proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True, bufsize=1)
            assert proc.stdout is not None
            deadline = None if timeout is None else t0 + timeout
            for line in proc.stdout:  # stream the benchmark's own table as it runs
                print(line, end="", flush=True)
                tail = (tail + [line.rstrip("\n")])[-20:]
                if deadline is not None and time.perf_counter() > deadline:
                    proc.kill()
                    break
            rc = proc.wait()
        except OSError as e:
            return {"benchmark": name, "ok": False, "error": f"could not start: {e}",
                    "wall_s": 0.0}
        wall = time.perf_counter() - t0
        if rc == 0 and out.is_file():
            result = json.loads(out.read_text())
            result.update(ok=True, wall_s=wall)
            return result
        why = f"exit status {rc}" if rc != 0 else "no JSON report written"
        if timeout is not None and wall > timeout:
            why = f"timed out after {timeout:.0f}s"
        return {"benchmark": name, "ok": False, "error": why, "output_tail": tail,
                "wall_s": wall}


def selection(only: Sequence[str] | None, size: str | None, bench_dir: str | Path = HERE
              ) -> list[str]:
    """The benchmark names `run_all` runs for `only` (None: all), checked with `size`.

    Raises:
      ValueError: an unknown benchmark name in `only`, or a bad size.
    """
    names = available(Path(bench_dir))
    if only:
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise ValueError(f"--only: unknown benchmark(s) {unknown}; available: {names}")
        names = [n for n in names if n in set(only)]
    if size not in (None, "small", "full"):
        raise ValueError(f"--size={size!r} is invalid; expected 'small' or 'full'")
    return names


def run_all(only: Sequence[str] | None = None, size: str | None = None,
            out: str | Path | None = None, timeout: float | None = None,
            bench_dir: str | Path = HERE) -> dict[str, Any]:
    """Runs the selected benchmarks; prints the combined report; writes JSON if `out`.

    Returns:
      {"env", "size", "results": [per-benchmark report or failure], "failed": [names]}.

    Raises:
      ValueError: an unknown benchmark name in `only`, or a bad size.
    """
    names = selection(only, size, bench_dir)
    results = [_run_one(n, size, timeout, Path(bench_dir)) for n in names]
    env = C.env()
    combined = {"env": env, "size": size or "auto", "results": results,
                "failed": [r["benchmark"] for r in results if not r["ok"]]}
    _print(combined)
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(combined, indent=2, default=str))
    return combined


def _print(combined: dict[str, Any]) -> None:
    e = combined["env"]
    print("\n" + "=" * 100)
    print(f"contactjax benchmarks | {e['device']} ({e['backend']}, {e['n_devices']} dev) | "
          f"jax {e['jax']} | mujoco {e.get('mujoco', '?')} | python {e['python']} | "
          f"{e['host_cpus']} host cpus | size {combined['size']} | {e['date']}")
    summary = []
    for r in combined["results"]:
        summary.append({"benchmark": r["benchmark"], "status": "ok" if r["ok"] else "FAILED",
                        "rows": len(r.get("rows", [])), "wall_s": r.get("wall_s", 0.0),
                        "error": r.get("error", "")})
    print(C.table(summary))
    for r in combined["results"]:
        print(f"\n-- {r['benchmark']}")
        if not r["ok"]:
            print(f"  FAILED: {r['error']}")
            for line in r.get("output_tail", [])[-5:]:
                print(f"    | {line}")
            continue
        print(C.table(r.get("rows", [])))
        for n in r.get("notes", []):
            print(f"  note: {n}")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n")[0])
    p.add_argument("--only", default=None, help="comma-separated names, e.g. sim,render")
    p.add_argument("--out", type=Path, default=None, help="write the combined JSON here")
    p.add_argument("--size", choices=("small", "full"), default=None)
    p.add_argument("--timeout", type=float, default=None, help="seconds per benchmark")
    args = p.parse_args(argv)
    only = [s.strip() for s in args.only.split(",") if s.strip()] if args.only else None
    try:
        result = run_all(only=only, size=args.size, out=args.out, timeout=args.timeout)
    except ValueError as e:
        print(f"benchmarks: error: {e}", file=sys.stderr)
        return 2
    return 0 if not result["failed"] else 1
