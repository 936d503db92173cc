"""benchmarks/_profile.py: per-kernel sums of a profiler trace, on hand-built traces."""

import numpy as np
import pytest
from jax.profiler import ProfileData

from benchmarks import _profile as P


def xspace(planes: list[tuple[str, dict[str, list[tuple]]]]) -> ProfileData:
    """A ProfileData from [(plane name, {line name: [(event name, start ns, duration ns[,
    hlo_op])]})]; a fourth entry becomes the event's "hlo_op" stat."""
    names: dict[str, int] = {}
    text = []
    for pid, (pname, lines) in enumerate(planes, 1):
        body = []
        for lid, (lname, events) in enumerate(lines.items(), 1):
            evs = "".join(f" events {{ metadata_id: {names.setdefault(e[0], len(names) + 1)} "
                          f"offset_ps: {e[1] * 1000} duration_ps: {e[2] * 1000}"
                          + (f' stats {{ metadata_id: 1 str_value: "{e[3]}" }}'
                             if len(e) > 3 else "") + " }"
                          for e in events)
            body.append(f'lines {{ id: {lid} name: "{lname}" timestamp_ns: 0{evs} }}')
        meta = "".join(f' event_metadata {{ key: {i} value {{ id: {i} name: "{n}" }} }}'
                       for n, i in names.items())
        meta += ' stat_metadata { key: 1 value { id: 1 name: "hlo_op" } }'
        text.append(f'planes {{ id: {pid} name: "{pname}" {" ".join(body)}{meta} }}')
    return ProfileData.from_serialized_xspace(
        ProfileData.text_proto_to_serialized_xspace("\n".join(text)))


def test_busy_time_is_the_length_of_the_union():
    rng = np.random.default_rng(0)
    for _ in range(50):
        starts = rng.integers(0, 900, size=rng.integers(1, 12))
        ends = starts + rng.integers(0, 120, size=starts.size)
        covered = np.zeros(1100, bool)  # independent: mark every covered nanosecond
        for s, e in zip(starts, ends, strict=True):
            covered[s:e] = True
        assert P.busy_time(zip(starts.tolist(), ends.tolist(), strict=True)) == covered.sum()
    assert P.busy_time([]) == 0.0


def test_kernel_summary_counts_stream_kernels_once_per_step():
    # Two steps; step 1: conv 0-400 on stream 1, fusion 300-500 on stream 2 (overlapping),
    # fusion 600-700; step 2: conv 1000-1400, fusion 1500-1600. The derived "XLA Ops" line
    # repeats the kernels and the host plane has its own events: neither may count.
    # The same kernel "conv" runs two instructions (conv.1, conv.2); the fusions name none.
    streams = {"Stream #1(Compute)": [("conv", 0, 400, "conv.1"), ("fusion", 600, 100),
                                      ("conv", 1000, 400, "conv.2"), ("fusion", 1500, 100)],
               "Stream #2(Compute)": [("fusion", 300, 200)],
               "XLA Ops": [("conv", 0, 400), ("fusion", 600, 100)],
               "XLA Modules": [("jit_step", 0, 700), ("jit_step", 1000, 600)]}
    trace = xspace([("/host:CPU", {"python": [("step", 0, 2000)]}),
                    ("/device:GPU:0", streams)])
    s = P.kernel_summary(trace, steps=2)
    assert s["device"] == "/device:GPU:0"
    assert s["kernels"] == pytest.approx(5 / 2)
    assert s["kernel_ms"] == pytest.approx((400 + 100 + 400 + 100 + 200) / 2 / 1e6)
    # union: [0, 500) + [600, 700) + [1000, 1400) + [1500, 1600) = 500 + 100 + 400 + 100
    assert s["busy_ms"] == pytest.approx(1100 / 2 / 1e6)
    assert s["module_ms"] == pytest.approx((700 + 600) / 2 / 1e6)
    top = {k["name"]: k for k in s["top"]}
    assert [k["name"] for k in s["top"]] == ["conv", "fusion"]  # ranked by time
    assert top["conv"]["per_step"] == 1.0 and top["conv"]["ms"] == pytest.approx(400 / 1e6)
    assert top["fusion"]["per_step"] == 1.5
    assert sum(k["share"] for k in s["top"]) == pytest.approx(1.0)
    assert [(o["op"], o["per_step"], o["ms"]) for o in s["top_ops"]] == [
        ("conv.1", 0.5, pytest.approx(200 / 1e6)), ("conv.2", 0.5, pytest.approx(200 / 1e6))]
    assert sum(o["share"] for o in s["top_ops"]) == pytest.approx(800 / 1200)


def test_kernel_summary_without_stream_lines_uses_the_non_derived_lines():
    trace = xspace([("/device:TPU:0", {"TensorCore": [("fusion", 0, 50)],
                                       "XLA Ops": [("fusion", 0, 50)]})])
    s = P.kernel_summary(trace, steps=1)
    assert s["kernel_ms"] == pytest.approx(50 / 1e6) and s["module_ms"] is None
    assert s["top_ops"] == []  # no kernel names an instruction


def test_kernel_summary_of_a_trace_without_a_device_plane():
    s = P.kernel_summary(xspace([("/host:CPU", {"python": [("step", 0, 10)]})]), steps=3)
    assert s["device"] is None and "no device plane" in s["note"]
    with pytest.raises(ValueError, match="steps=0"):
        P.kernel_summary(xspace([("/host:CPU", {})]), steps=0)


def test_top_tables_label_each_rows_kernels_and_instructions():
    prof = {"top": [{"name": "k" * 80, "per_step": 1.0, "ms": 2.0, "share": 0.5}],
            "top_ops": [{"op": "conv.1", "per_step": 2.0, "ms": 3.0, "share": 0.75},
                        {"op": "fusion.2", "per_step": 1.0, "ms": 1.0, "share": 0.25}]}
    rows = [{"impl": "ours", "norm": "none", "profile": prof},
            {"impl": "cpu row", "norm": "none", "profile": {"device": None}}]
    kernels, ops = P.top_tables(rows, ("impl", "norm"), n=1)
    assert kernels == [{"impl": "ours", "norm": "none", "rank": 0, "kernel": "k" * 72,
                        "per_step": 1.0, "ms": 2.0, "share": 0.5}]
    assert ops == [{"impl": "ours", "norm": "none", "rank": 0, "hlo_op": "conv.1",
                    "per_step": 2.0, "ms": 3.0, "share": 0.75}]
