"""What a compiled XLA program runs per call, read from its optimized HLO text.

    module = parse_hlo(compiled.as_text())
    counts = op_counts(module, unknown_trip=40)   # ops executed per call, by part

An "op" is one instruction of a non-fused computation that does work: a fusion, a dot, a
convolution, a custom call, a copy, ... (parameters, constants, tuples, get-tuple-element and
bitcasts are free). On a GPU each op is about one kernel launch, so the count is a CPU-computable
stand-in for the kernels per step that a GPU profile measures (XLA:CPU fuses differently, so it
is a proxy there). Loops are counted as run: a while's body and condition times its trip count
(XLA's `known_trip_count`, which every `lax.scan` and static `fori_loop` has), a data-dependent
loop (an adaptive ODE solve) times `unknown_trip`; a conditional counts its costliest or its
cheapest branch (`branch`).

Parts: every instruction carries the `op_name` JAX gave it, the path of `jax.named_scope`s and
transformations it was traced under, e.g. "jit(call)/transpose(jvp(ode))/while/body/dot_general".
`part_of` names the outermost scope of PARTS on that path and whether it is wrapped in
`transpose(...)` (the backward pass) or not (the forward, `jvp(...)` included).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any, NamedTuple

PARTS = ("data", "encoder", "decoder", "classifier", "ode", "optimizer")
FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all",
        "opt-barrier", "add-dependency", "domain", "partition-id", "replica-id"}

_HEADER = re.compile(r"^(ENTRY\s+)?%?([^\s(]+)\s*\(.*->.*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([^\s=]+)\s*=\s*(.*)$")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_TRIP = re.compile(r'"known_trip_count"\s*:\s*\{\s*"n"\s*:\s*"(\d+)"')
_CALLEE = {key: re.compile(rf"\b{key}=%?([\w.\-]+)") for key in
           ("calls", "condition", "body", "to_apply", "true_computation", "false_computation")}
_BRANCHES = re.compile(r"branch_computations=\{([^}]*)\}")
_WRAPPER = re.compile(r"^([\w\-]+)\((.*)\)$")


class Instr(NamedTuple):
    """One HLO instruction: name, opcode, op_name metadata ("" if none), the computations it
    calls ({"body": ..., "condition": ..., "branches": [...], ...}) and a known trip count."""

    name: str
    opcode: str
    op_name: str
    callees: dict[str, Any]
    trip_count: int | None


class Module(NamedTuple):
    """A parsed HLO module: {computation name: [Instr]} and the entry computation's name."""

    computations: dict[str, list[Instr]]
    entry: str


def _shape_end(rest: str) -> int:
    """Where the shape at the start of `rest` ends: a tuple in balanced parentheses, or one
    token."""
    if not rest.startswith("("):
        return rest.find(" ")
    depth = 0
    for pos, ch in enumerate(rest):
        depth += (ch == "(") - (ch == ")")
        if depth == 0:
            return pos + 1
    return len(rest)


def _opcode(rest: str) -> str:
    """The opcode after `name = `: past the shape, up to the operand list's "("."""
    tail = rest[_shape_end(rest):].lstrip()
    return tail[:tail.find("(")] if "(" in tail else tail.split(" ")[0]


def _parse_instr(line: str) -> Instr | None:
    m = _INSTR.match(line)
    if m is None:
        return None
    name, rest = m.group(1), m.group(2)
    callees: dict[str, Any] = {k: r.group(1) for k, r in
                               ((k, p.search(line)) for k, p in _CALLEE.items()) if r}
    branches = _BRANCHES.search(line)
    if branches:
        callees["branches"] = [b.strip().lstrip("%") for b in branches.group(1).split(",")]
    op = _OP_NAME.search(line)
    trip = _TRIP.search(line)
    return Instr(name, _opcode(rest), op.group(1) if op else "", callees,
                 int(trip.group(1)) if trip else None)


def parse_hlo(text: str) -> Module:
    """The computations of an HLO module's text (`compiled.as_text()`).

    Raises:
      ValueError: if the text has no ENTRY computation.
    """
    comps: dict[str, list[Instr]] = {}
    entry, current = None, None
    for line in text.splitlines():
        head = _HEADER.match(line)
        if head:
            current = head.group(2)
            comps[current] = []
            if head.group(1):
                entry = current
        elif line.startswith("}"):
            current = None
        elif current is not None:
            ins = _parse_instr(line)
            if ins is not None:
                comps[current].append(ins)
    if entry is None:
        raise ValueError("parse_hlo: the text has no ENTRY computation (not an HLO module?)")
    return Module(comps, entry)


def part_of(op_name: str, parts: Sequence[str] = PARTS) -> tuple[str, str]:
    """(part, "forward" | "backward") of an op_name: the outermost path component whose scope,
    once transformation wrappers (jvp(...), transpose(...), vmap(...)) are removed, is in
    `parts`; backward if one of its wrappers is transpose. ("other", "") when none is."""
    for comp in op_name.split("/"):
        wrappers = []
        m = _WRAPPER.match(comp)
        while m:
            wrappers.append(m.group(1))
            comp = m.group(2)
            m = _WRAPPER.match(comp)
        if comp in parts:
            return comp, "backward" if "transpose" in wrappers else "forward"
    return "other", ""


def op_names(module: Module) -> dict[str, str]:
    """{instruction name: op_name} over every computation (to label a trace's hlo_op)."""
    return {i.name: i.op_name for instrs in module.computations.values() for i in instrs}


def op_counts(module: Module, unknown_trip: float | None = None,
              branch: str = "max") -> dict[str, Any]:
    """Ops executed by one call of the program, in total and per (part, direction).

    Args:
      module: `parse_hlo`'s result.
      unknown_trip: iterations assumed for a while loop without a known trip count (None:
        count its body once, and say so in "unknown_loops").
      branch: "max" or "min": a conditional counts its costliest or its cheapest branch (the
        fixed-step solve's adaptive fallback runs only when the error check fails).

    Returns:
      {"ops": float, "by_part": {"part/direction" or "other": float}, "dots": float (dot and
       convolution instructions executed, fused ones included), "unknown_loops": int,
       "static_ops": int (working instructions of the non-fused computations, each once)}.
    """
    if branch not in ("max", "min"):
        raise ValueError(f"op_counts: branch must be 'max' or 'min', got {branch!r}")
    comps = module.computations
    by_part: dict[str, float] = {}
    acc = {"dots": 0.0, "unknown": 0}
    seen: set[str] = set()

    def fused_dots(comp: str) -> int:
        return sum(1 if i.opcode in ("dot", "convolution") else
                   fused_dots(i.callees["calls"]) if i.opcode == "fusion" else 0
                   for i in comps.get(comp, []))

    def add(comp: str, times: float) -> None:
        seen.add(comp)
        for ins in comps.get(comp, []):
            c = ins.callees
            if ins.opcode == "while":
                trip = ins.trip_count
                if trip is None:
                    acc["unknown"] += 1
                    trip = 1 if unknown_trip is None else unknown_trip
                add(c["body"], times * trip)
                add(c["condition"], times * (trip + 1))
            elif ins.opcode == "conditional":
                branches = c.get("branches") or [c[k] for k in ("true_computation",
                                                                "false_computation") if k in c]
                costs = {b: op_counts(Module(comps, b), unknown_trip, branch)["ops"]
                         for b in branches}
                add((max if branch == "max" else min)(costs, key=costs.get), times)
            elif ins.opcode == "call":
                add(c["to_apply"], times)
            elif ins.opcode not in FREE:
                part, direction = part_of(ins.op_name)
                key = f"{part}/{direction}" if direction else part
                by_part[key] = by_part.get(key, 0.0) + times
                if ins.opcode in ("dot", "convolution"):
                    acc["dots"] += times
                elif ins.opcode == "fusion":
                    acc["dots"] += times * fused_dots(c["calls"])

    add(module.entry, 1.0)
    static = sum(1 for comp in seen for i in comps.get(comp, [])
                 if i.opcode not in FREE | {"while", "conditional", "call"})
    return {"ops": sum(by_part.values()), "by_part": dict(sorted(by_part.items())),
            "dots": acc["dots"], "unknown_loops": acc["unknown"], "static_ops": static}


