"""Where a step's device time goes: per-kernel sums from a `jax.profiler` trace.

Two programs with the same kernel count and bytes can still differ in time: a library call may
pick another algorithm, a kernel may run longer, or the device may sit idle between kernels
(launch latency, host synchronisation). A trace of a few steps tells these apart:

    summary = profile_steps(run, trace_dir, steps=20)   # run() executes one blocked step

`summary` holds per step: the summed kernel time (`kernel_ms`), the time the device was busy
with at least one kernel (`busy_ms`, the union of the kernels' intervals, so overlapping streams
count once), the device span of the compiled program (`module_ms`, from the profiler's
"XLA Modules" line where there is one), the kernel launches (`kernels`), the kernels ranked
by time (`top`), and the same summed per XLA instruction (`top_ops`, from the "hlo_op" stat
the GPU runtime attaches to each kernel; match it to the compiled program's HLO text). Given
the program's {instruction: op_name} (`_hlo.op_names`), `parts` sums the kernels and their time
per part of the step (the `jax.named_scope` on the op_name path, forward or backward:
`_hlo.part_of`). The host-side wall time of a step minus `busy_ms` is the device's idle time.

Only device planes ("/device:...") are read, and of them the per-stream lines the profiler
recorded from the driver ("Stream #..."); the lines it derives from those ("XLA Ops", "XLA
Modules", ...) would count every kernel twice. A CPU trace has no device plane: its XLA:CPU
thunks (one event per HLO instruction on the runtime's executor threads) stand in for kernels.
Reads the trace with `jax.profiler.ProfileData` (no TensorBoard).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from benchmarks import _hlo

MODULE_LINE = "XLA Modules"
# Lines the profiler derives from the stream lines (counting them would double-count kernels).
DERIVED_LINES = {MODULE_LINE, "XLA Ops", "XLA TraceMe", "Steps", "Framework Ops",
                 "Framework Name Scope", "Source code", "Launch Stats"}


def busy_time(intervals: Iterable[tuple[float, float]]) -> float:
    """Length of the union of [start, end) intervals (overlaps counted once)."""
    total, cur_start, cur_end = 0.0, None, None
    for start, end in sorted(intervals):
        if cur_end is None or start > cur_end:
            if cur_end is not None:
                total += cur_end - cur_start
            cur_start, cur_end = start, end
        else:
            cur_end = max(cur_end, end)
    if cur_end is not None:
        total += cur_end - cur_start
    return total


def _hlo_op(event: Any) -> str | None:
    for name, value in event.stats:
        if name == "hlo_op":
            return str(value)
    return None


CPU_PLANE = "/host:CPU"
CPU_RUNTIME_LINE = "tf_XLAPjRtCpuClient"  # XLA:CPU's executor threads: one event per thunk
CPU_MARKERS = ("ThreadpoolListener", "end: ")  # thread-pool bookkeeping, not thunks


def device_events(xspace: Any) -> dict[str, list[tuple[str, float, float, str | None]]]:
    """{device plane name: [(kernel name, start_ns, end_ns, hlo_op or None)]} of a
    `ProfileData`'s kernels.

    Per plane, the "Stream ..." lines if it has any, else every line not in DERIVED_LINES.
    A trace without a device plane (XLA:CPU) gives its thunks instead, under CPU_PLANE: the
    events of the runtime's executor threads, each named after its HLO instruction (which is
    also its hlo_op); a thunk's time includes the Eigen threads it fans out to.
    """
    out = {}
    for plane in xspace.planes:
        if not plane.name.startswith("/device:"):
            continue
        lines = list(plane.lines)
        streams = [ln for ln in lines if ln.name.startswith("Stream")]
        use = streams or [ln for ln in lines if ln.name not in DERIVED_LINES]
        out[plane.name] = [(ev.name, float(ev.start_ns), float(ev.start_ns + ev.duration_ns),
                            _hlo_op(ev)) for ln in use for ev in ln.events]
    if not any(out.values()):
        for plane in xspace.planes:
            if plane.name != CPU_PLANE:
                continue
            out[CPU_PLANE] = [
                (ev.name, float(ev.start_ns), float(ev.start_ns + ev.duration_ns), ev.name)
                for ln in plane.lines if ln.name.startswith(CPU_RUNTIME_LINE)
                for ev in ln.events if not ev.name.startswith(CPU_MARKERS)]
    return out


def module_times(xspace: Any, plane_name: str) -> list[float]:
    """Durations (ns) of the compiled programs on a device plane's "XLA Modules" line."""
    for plane in xspace.planes:
        if plane.name == plane_name:
            return [float(ev.duration_ns) for ln in plane.lines if ln.name == MODULE_LINE
                    for ev in ln.events]
    return []


def part_table(events: Sequence[tuple[str, float, float, str | None]], steps: int,
               op_names: dict[str, str]) -> list[dict[str, Any]]:
    """Kernels and kernel time per part of the step, per step, largest first.

    events: (kernel, start_ns, end_ns, hlo_op); op_names: {instruction: op_name} of the traced
    program. A kernel whose hlo_op is missing or unknown to op_names counts as "other".

    Returns:
      [{"part": "ode/backward" | ... | "other", "kernels", "ms", "share"}].
    """
    acc: dict[str, list[float]] = {}
    total = 0.0
    for _, start, end, op in events:
        part, direction = _hlo.part_of(op_names.get(op, "")) if op else ("other", "")
        a = acc.setdefault(f"{part}/{direction}" if direction else part, [0, 0.0])
        a[0] += 1
        a[1] += end - start
        total += end - start
    return [{"part": k, "kernels": n / steps, "ms": t / steps / 1e6,
             "share": t / total if total else float("nan")}
            for k, (n, t) in sorted(acc.items(), key=lambda kv: -kv[1][1])]


def kernel_summary(xspace: Any, steps: int, top: int = 15,
                   op_names: dict[str, str] | None = None) -> dict[str, Any]:
    """Per-step kernel statistics of a trace of `steps` identical steps on one device.

    Args:
      xspace: a `jax.profiler.ProfileData`.
      steps: how many steps the trace holds (the sums are divided by it).
      top: how many kernels to list, by total time.
      op_names: the traced program's {instruction name: op_name}; adds "parts".

    Returns:
      {"device", "steps", "kernels", "kernel_ms", "busy_ms", "module_ms" (None without an
      "XLA Modules" line), "top": [{"name", "per_step", "ms", "share"}], "top_ops": the same
      per "hlo_op" as {"op", ...} (empty if no kernel names one), and with op_names "parts"
      (`part_table`)}, all per step; with no device plane {"device": None, "steps", "note"}.
    """
    if steps < 1:
        raise ValueError(f"steps={steps}: expected at least 1")
    planes = {k: v for k, v in device_events(xspace).items() if v}
    if not planes:
        return {"device": None, "steps": steps,
                "note": "the trace has no device plane with kernels (a CPU run?)"}
    name = max(planes, key=lambda k: len(planes[k]))  # the device the steps ran on
    events = planes[name]
    total = sum(end - start for _, start, end, _ in events)

    def ranked(key: int, label: str) -> list[dict[str, Any]]:
        acc: dict[str, list[float]] = {}
        for ev in events:
            if ev[key] is not None:
                a = acc.setdefault(ev[key], [0, 0.0])
                a[0] += 1
                a[1] += ev[2] - ev[1]
        return [{label: k, "per_step": n / steps, "ms": t / steps / 1e6,
                 "share": t / total if total else float("nan")}
                for k, (n, t) in sorted(acc.items(), key=lambda kv: -kv[1][1])[:top]]

    modules = module_times(xspace, name)
    out = {"device": name, "steps": steps, "kernels": len(events) / steps,
           "kernel_ms": total / steps / 1e6,
           "busy_ms": busy_time((s, e) for _, s, e, _ in events) / steps / 1e6,
           "module_ms": sum(modules) / steps / 1e6 if modules else None,
           "top": ranked(0, "name"), "top_ops": ranked(3, "op")}
    if op_names is not None:
        out["parts"] = part_table(events, steps, op_names)
    return out


def profile_steps(run: Callable[[], Any], trace_dir: str | Path, steps: int = 20,
                  top: int = 15, steps_per_call: int = 1,
                  op_names: dict[str, str] | None = None) -> dict[str, Any]:
    """Traces `steps` calls of `run` (each must block) and summarises their kernels per step,
    where one call runs `steps_per_call` steps (a fused program); op_names: see
    `kernel_summary`.

    The trace stays in `trace_dir` (TensorBoard's profile plugin or xprof can open it).
    """
    import jax
    from jax.profiler import ProfileData

    trace_dir = Path(trace_dir)
    run()  # warm: no first-call work in the trace
    with jax.profiler.trace(str(trace_dir)):
        for _ in range(steps):
            run()
    files = sorted(trace_dir.rglob("*.xplane.pb"), key=lambda p: p.stat().st_mtime)
    if not files:
        raise RuntimeError(f"jax.profiler.trace wrote no *.xplane.pb under {trace_dir}")
    summary = kernel_summary(ProfileData.from_file(str(files[-1])), steps * steps_per_call, top,
                             op_names)
    summary["trace"] = str(files[-1])
    return summary


def profile_program(run: Callable[[], Any], compiled: Any, trace_root: Path, name: str,
                    steps: int, steps_per_call: int = 1) -> dict[str, Any]:
    """`profile_steps` into trace_root/<slug of name>/, with the kernels summed per part of the
    step ("parts") from the compiled program's HLO text, which is also written to
    trace_root/<slug>.hlo.txt (to match the "hlo_op" of `top_ops` to instructions)."""
    slug = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")
    try:
        text = compiled.as_text()
    except Exception as e:  # noqa: BLE001 - not every backend gives HLO text
        text, error = None, repr(e)
    names = _hlo.op_names(_hlo.parse_hlo(text)) if text else None
    summary = profile_steps(run, trace_root / slug, steps, steps_per_call=steps_per_call,
                            op_names=names)
    if text:
        trace_root.mkdir(parents=True, exist_ok=True)
        (trace_root / f"{slug}.hlo.txt").write_text(text)
    else:
        summary["hlo_error"] = error
    return summary


def top_tables(rows: list[dict[str, Any]], keys: Sequence[str], n: int = 10
               ) -> list[list[dict[str, Any]]]:
    """Two tables from rows holding a `profile_steps` summary under "profile": the top `n`
    kernels and the top `n` instructions of each row, labelled by the row's `keys` columns
    (rows without a device profile add nothing)."""
    tables = []
    for key, label, field in (("top", "kernel", "name"), ("top_ops", "hlo_op", "op")):
        tables.append([{**{c: r[c] for c in keys}, "rank": i, label: k[field][:72],
                        "per_step": k["per_step"], "ms": k["ms"], "share": k["share"]}
                       for r in rows for i, k in enumerate(r.get("profile", {}).get(key, [])[:n])])
    return tables
