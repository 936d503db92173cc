"""benchmarks/_hlo.py and the per-part sums of benchmarks/_profile.py: hand-written HLO text,
hand-built traces, and real compiled programs whose loop counts are known."""

import jax
import jax.numpy as jnp
import pytest

from benchmarks import _hlo as H
from benchmarks import _profile as P


@pytest.mark.parametrize(("op_name", "want"), [
    ("jit(call)/jvp(encoder)/conv_general_dilated", ("encoder", "forward")),
    ("jit(call)/transpose(jvp(ode))/while/body/classifier/dot_general", ("ode", "backward")),
    ("jit(call)/while/body/ode/classifier/tanh", ("ode", "forward")),  # the outermost part
    ("jit(call)/optimizer/mul", ("optimizer", "forward")),
    ("jit(f)/vmap(jvp(decoder))/add", ("decoder", "forward")),
    ("jit(f)/transpose(vmap(jvp(data)))/gather", ("data", "backward")),
    ("jit(f)/while/body/add", ("other", "")),
    ("jit(f)/encoders/add", ("other", "")),  # a scope named like a part is not the part
    ("", ("other", "")),
])
def test_part_of_names_the_outermost_scope_and_the_direction(op_name, want):
    assert H.part_of(op_name) == want


HLO = """HloModule jit_step, entry_computation_layout={(f32[4]{0})->f32[4]{0}}

FileNames
1 "x.py"

%fused_a (p0: f32[4], p1: f32[4,4]) -> f32[4] {
  %p0 = f32[4]{0} parameter(0)
  %p1 = f32[4,4]{1,0} parameter(1)
  %d = f32[4]{0} dot(%p0, %p1), lhs_contracting_dims={0}, rhs_contracting_dims={0}
  ROOT %t = f32[4]{0} tanh(%d)
}

%body (s: (s32[], f32[4])) -> (s32[], f32[4]) {
  %s = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%s), index=0
  %x = f32[4]{0} get-tuple-element(%s), index=1
  %w = f32[4,4]{1,0} constant({...})
  %f = f32[4]{0} fusion(%x, %w), kind=kOutput, calls=%fused_a, metadata={op_name="jit(step)/jvp(ode)/while/body/tanh"}
  %g = f32[4]{0} dot(%f, %w), lhs_contracting_dims={0}, rhs_contracting_dims={0}, metadata={op_name="jit(step)/transpose(jvp(ode))/while/body/dot_general"}
  %one = s32[] constant(1)
  %i1 = s32[] add(%i, %one), metadata={op_name="jit(step)/while/add"}
  ROOT %r = (s32[], f32[4]{0}) tuple(%i1, %g)
}

%cond (s.1: (s32[], f32[4])) -> pred[] {
  %s.1 = (s32[], f32[4]{0}) parameter(0)
  %i.1 = s32[] get-tuple-element(%s.1), index=0
  %n = s32[] constant(4)
  ROOT %lt = pred[] compare(%i.1, %n), direction=LT
}

%cheap (a: f32[4]) -> f32[4] {
  %a = f32[4]{0} parameter(0)
  ROOT %neg = f32[4]{0} negate(%a), metadata={op_name="jit(step)/optimizer/neg"}
}

%dear (b: f32[4]) -> f32[4] {
  %b = f32[4]{0} parameter(0)
  %e = f32[4]{0} exponential(%b), metadata={op_name="jit(step)/optimizer/exp"}
  ROOT %l = f32[4]{0} log(%e), metadata={op_name="jit(step)/optimizer/log"}
}

ENTRY %main (x.2: f32[4]) -> f32[4] {
  %x.2 = f32[4]{0} parameter(0)
  %z = s32[] constant(0)
  %t0 = (s32[], f32[4]{0}) tuple(%z, %x.2)
  %known = (s32[], f32[4]{0}) while(%t0), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"4"}}
  %adaptive = (s32[], f32[4]{0}) while(%known), condition=%cond, body=%body
  %y = f32[4]{0} get-tuple-element(%adaptive), index=1
  %p = pred[] constant(true)
  %c = f32[4]{0} conditional(%p, %y, %y), branch_computations={%cheap, %dear}
  ROOT %out = f32[4]{0} copy(%c), metadata={op_name="jit(step)/encoder/copy"}
}
"""  # noqa: E501 - HLO text as XLA prints it


def test_op_counts_of_hand_written_hlo():
    m = H.parse_hlo(HLO)
    assert m.entry == "main" and set(m.computations) == {"fused_a", "body", "cond", "cheap",
                                                         "dear", "main"}
    body = {i.name: i for i in m.computations["body"]}
    assert body["f"].opcode == "fusion" and body["f"].callees["calls"] == "fused_a"
    assert body["f"].op_name == "jit(step)/jvp(ode)/while/body/tanh"
    known = {i.name: i for i in m.computations["main"]}["known"]
    assert known.trip_count == 4 and known.callees == {"condition": "cond", "body": "body"}
    # a body run = fusion + dot + add (3 ops, 2 dots); a condition run = compare (1 op).
    # known loop: 4 bodies + 5 conditions; the other: 10 bodies + 11 conditions;
    # the conditional's costlier branch (2 ops), the entry's copy.
    c = H.op_counts(m, unknown_trip=10)
    assert c["by_part"] == {"ode/forward": 14, "ode/backward": 14, "other": 14 + 16,
                            "optimizer/forward": 2, "encoder/forward": 1}
    assert c["ops"] == 14 * 3 + 16 + 2 + 1
    assert c["dots"] == 14 * 2 and c["unknown_loops"] == 1
    # static: body 3 + cond 1 + dear 2 + entry's copy 1 (each once; the fused dot not)
    assert c["static_ops"] == 7
    cheap = H.op_counts(m, unknown_trip=10, branch="min")
    assert cheap["by_part"]["optimizer/forward"] == 1 and cheap["ops"] == c["ops"] - 1
    with pytest.raises(ValueError, match="branch must be 'max' or 'min'"):
        H.op_counts(m, branch="taken")
    once = H.op_counts(m)  # without a guess the data-dependent loop runs once
    assert once["ops"] == 5 * 3 + 7 + 2 + 1
    assert H.op_names(m)["g"] == "jit(step)/transpose(jvp(ode))/while/body/dot_general"
    with pytest.raises(ValueError, match="no ENTRY"):
        H.parse_hlo("HloModule empty\n")


def _program(n_iter):
    def loss(w, x):
        with jax.named_scope("ode"):
            def body(h, _):
                return jnp.tanh(h @ w), None
            h, _ = jax.lax.scan(body, x, None, length=n_iter)
        with jax.named_scope("decoder"):
            return jnp.sum(h ** 2)

    w, x = jnp.ones((8, 8)) * 0.1, jnp.ones((3, 8))
    return H.parse_hlo(jax.jit(jax.grad(loss)).lower(w, x).compile().as_text())


def test_op_counts_of_a_compiled_scan_grow_with_its_length():
    c5, c10 = H.op_counts(_program(5)), H.op_counts(_program(10))
    assert c5["unknown_loops"] == c10["unknown_loops"] == 0  # a scan's trip count is known
    # the forward runs one dot per iteration; the backward two (for h and for w)
    assert c10["dots"] - c5["dots"] == 5 * 3
    for key in ("ode/forward", "ode/backward"):
        per_iter = (c10["by_part"][key] - c5["by_part"][key]) / 5
        assert per_iter >= 1 and per_iter == int(per_iter)
    assert c5["by_part"].get("decoder/forward", 0) + c5["by_part"].get("decoder/backward",
                                                                         0) >= 1


def test_part_table_sums_kernels_per_part():
    names = {"fusion.1": "jit(s)/jvp(encoder)/conv", "fusion.2": "jit(s)/transpose(jvp(ode))/dot",
             "fusion.3": "jit(s)/transpose(jvp(ode))/while/body/classifier/add"}
    events = [("k", 0, 100, "fusion.1"), ("k", 100, 400, "fusion.2"), ("k", 500, 600, "fusion.3"),
              ("memcpy", 600, 700, None), ("k", 700, 800, "fusion.9"),
              ("k", 1000, 1100, "fusion.1")]
    rows = P.part_table(events, steps=2, op_names=names)
    assert [r["part"] for r in rows] == ["ode/backward", "encoder/forward", "other"]
    by = {r["part"]: r for r in rows}
    assert by["ode/backward"]["kernels"] == 1.0 and by["ode/backward"]["ms"] == pytest.approx(
        400 / 2 / 1e6)
    assert by["encoder/forward"]["kernels"] == 1.0
    assert by["other"]["kernels"] == 1.0  # the memcpy and the unknown instruction
    assert sum(r["share"] for r in rows) == pytest.approx(1.0)


def test_bench_train_counts_per_step_and_joins_the_profile_per_part():
    from benchmarks import bench_train

    c = bench_train.hlo_counts(H.parse_hlo(HLO), ode_steps=10, steps_per_program=2)
    # per step of a 2-step program; the adaptive loop at 10 iterations, the cheaper branch
    assert c["hlo_ops"] == (61 - 1) / 2 and c["hlo_dots"] == 14
    assert c["hlo_ode_ops"] == 14 and c["hlo_parts"]["optimizer/forward"] == 0.5
    assert bench_train.hlo_counts(None, 10, 1) == {}
    row = {"model": "residual", "runs": 1, "step_ms": 5.0, "busy_ms": 3.5, **c,
           "profile": {"parts": [{"part": "ode/backward", "kernels": 9.0, "ms": 2.0,
                                  "share": 0.8}]}}
    rows = {r["part"]: r for r in bench_train.part_rows([row, {**row, "runs": 2}])}
    assert rows["ode/backward"]["hlo_ops"] == 7 and rows["ode/backward"]["kernels"] == 9.0
    assert rows["encoder/forward"]["kernels"] is None  # counted in the HLO, not in the trace
    assert rows["idle (step - busy)"]["ms"] == pytest.approx(1.5)
    assert len(rows) == len(c["hlo_parts"]) + 1  # the sweep row adds nothing
