"""Neural-ODE solve: forward and loss+gradient time, evaluations, memory, error vs float64.

Workload (shared/GPU.md): MLP 16→128→128→16 tanh vector field, y0 [B, 16], 50 save times on
[0, 1], Dopri5, rtol 1e-5, atol 1e-6, float32, matmul precision "highest". `--size full`: B = 1024
(the issue's size, default on GPU); `--size small`: B = 64 (CPU).

Rows: contactjax.ode in each adjoint mode, batch as one system (shared step) and under vmap
(per-sample steps); in the same run diffrax (RecursiveCheckpointAdjoint, BacksolveAdjoint, and
vmap), jax.experimental.ode.odeint and torchdiffeq odeint / odeint_adjoint (CUDA when there), each
skipped when not importable. Errors are against a float64 solve of the same problem
(contactjax.ode at rtol 1e-10, checkpoint gradients, validated against scipy in tests/ode).

Columns: fwd_ms / grad_ms (median wall time of the jitted forward and loss+gradient, compile
excluded), compile_s (forward + gradient programs), steps / fevals (forward solve), mem_MB (XLA's
temp + argument + output bytes of the gradient program; torch: max CUDA memory allocated),
y_err (max |ys - ys64| / max |ys64|), g_err (relative L2 error of dL/dparams vs float64).

    python benchmarks/bench_ode.py [--size small|full] [--out FILE] [--skip diffrax,torch,...]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import _common as C  # noqa: E402

T_SAVE = 50
DIMS = (16, 128, 128, 16)
RTOL, ATOL = 1e-5, 1e-6
MAX_STEPS = 128


def _params(np_rng: np.random.Generator) -> list[dict[str, np.ndarray]]:
    """LeCun-normal weights scaled by 2 (a non-trivial flow: ~17 accepted steps at B=1024)."""
    out = []
    for i, o in zip(DIMS[:-1], DIMS[1:], strict=True):
        out.append({"w": (2.0 * np_rng.normal(size=(i, o)) / np.sqrt(i)).astype(np.float32),
                    "b": (0.1 * np_rng.normal(size=o)).astype(np.float32)})
    return out


def _mlp_jax(y, t, p):
    import jax.numpy as jnp

    h = jnp.tanh(y @ p[0]["w"] + p[0]["b"])
    h = jnp.tanh(h @ p[1]["w"] + p[1]["b"])
    return h @ p[2]["w"] + p[2]["b"]


def _loss(ys):
    import jax.numpy as jnp

    return jnp.mean(ys[1:] ** 2)


def _flat(tree) -> np.ndarray:
    import jax

    return np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree.leaves(tree)])


def _errors(ys, grads, ref) -> dict[str, float]:
    ys = np.asarray(ys, np.float64)
    out = {"y_err": float(np.max(np.abs(ys - ref["ys"])) / np.max(np.abs(ref["ys"])))}
    if grads is not None:
        g = _flat(grads)
        out["g_err"] = float(np.linalg.norm(g - ref["g"]) / np.linalg.norm(ref["g"]))
    return out


def _mem_mb(compiled) -> float | None:
    try:
        m = compiled.memory_analysis()
        return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**20
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def _time_jax(name: str, fwd, lossgrad, args, ref, repeats: int, stats_fn=None) -> dict[str, Any]:
    """Compiles and times a forward (returning ys) and a loss+grad (returning (loss, grads))."""
    import jax

    cf, tf = C.compile_time(jax.jit(fwd), *args)
    cg, tg = C.compile_time(jax.jit(lossgrad), *args)
    ys = C.block(cf(*args))
    t0 = time.perf_counter()
    _, grads = C.block(cg(*args))
    one = time.perf_counter() - t0
    # slow rows (per-sample backsolve/direct) get fewer repeats: about 2 s each at most
    reps = max(3, min(repeats, int(2.0 / max(one, 1e-9))))
    rf = C.time_fn(lambda: C.block(cf(*args)), repeats=repeats)
    rg = C.time_fn(lambda: C.block(cg(*args)), repeats=reps, warmup=1 if reps < repeats else 2)
    row = {"method": name, "fwd_ms": rf["median_s"] * 1e3, "grad_ms": rg["median_s"] * 1e3,
           "compile_s": tf + tg, "mem_MB": _mem_mb(cg)}
    if stats_fn is not None:
        row.update(stats_fn(*args))
    row.update(_errors(ys, grads, ref))
    return row


def _reference(y0, params) -> dict[str, np.ndarray]:
    import jax
    import jax.numpy as jnp

    from contactjax.ode import StepController, odeint

    with jax.enable_x64():
        y64 = jnp.asarray(y0, jnp.float64)
        p64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)
        ts = jnp.linspace(0.0, 1.0, T_SAVE)

        def loss(p):
            ys = odeint(_mlp_jax, y64, ts, p,
                        controller=StepController(rtol=1e-10, atol=1e-12, max_steps=4096))
            return _loss(ys), ys

        (_, ys), g = jax.jit(jax.value_and_grad(loss, has_aux=True))(p64)
        return {"ys": np.asarray(ys), "g": _flat(g)}


def _ours(y0, params, ref, repeats, all_vmap: bool) -> list[dict[str, Any]]:
    import jax
    import jax.numpy as jnp

    from contactjax.ode import Adjoint, StepController, solve

    ts = jnp.linspace(0.0, 1.0, T_SAVE)
    rows = []
    variants = [(m, b, "") for m in ("checkpoint", "backsolve", "direct")
                for b in ("shared", "vmap")] + [("backsolve", "shared", "bosh3")]
    for mode, batching, back in variants:
        if batching == "vmap" and mode != "checkpoint" and not all_vmap:
            continue  # per-sample backsolve / direct are slow by construction (README)
        kw = dict(controller=StepController(rtol=RTOL, atol=ATOL, max_steps=MAX_STEPS),
                  adjoint=Adjoint(mode, backsolve_method=back or "dopri5"),
                  precision="highest")

        if batching == "shared":
            def sol_fn(y0, p, kw=kw):
                return solve(_mlp_jax, y0, ts, p, **kw)
        else:
            def sol_fn(y0, p, kw=kw):
                sol = jax.vmap(lambda y: solve(_mlp_jax, y, ts, p, **kw))(y0)
                return sol._replace(ys=jnp.swapaxes(sol.ys, 0, 1))

        def fwd(y0, p, sol_fn=sol_fn):
            return sol_fn(y0, p).ys

        def lossgrad(y0, p, sol_fn=sol_fn):
            return jax.value_and_grad(lambda p: _loss(sol_fn(y0, p).ys))(p)

        def stats(y0, p, sol_fn=sol_fn):
            s = jax.jit(sol_fn)(y0, p)
            st = jax.tree.map(np.asarray, s.stats)
            return {"steps": float(np.mean(st.num_accepted)),
                    "fevals": float(np.mean(st.num_fevals)),
                    "status": int(np.max(np.asarray(s.status)))}

        name = f"ours {mode} {batching}" + (f", {back} backward" if back else "")
        rows.append(_time_jax(name, fwd, lossgrad, (y0, params), ref, repeats, stats))
    return rows


def _diffrax(y0, params, ref, repeats) -> list[dict[str, Any]]:
    try:
        import diffrax
    except ImportError:
        return [{"method": "diffrax (not installed)"}]
    import jax
    import jax.numpy as jnp

    ts = jnp.linspace(0.0, 1.0, T_SAVE)
    term = diffrax.ODETerm(lambda t, y, p: _mlp_jax(y, t, p))
    rows = []
    for adj_name, adj in (("RecursiveCheckpoint", diffrax.RecursiveCheckpointAdjoint()),
                          ("Backsolve", diffrax.BacksolveAdjoint())):
        for batching in ("shared", "vmap"):
            if batching == "vmap" and adj_name == "Backsolve":
                continue  # 368 ms on H100 (GPU.md): not a contender

            def one(y0, p, adj=adj):
                with jax.default_matmul_precision("highest"):
                    return diffrax.diffeqsolve(
                        term, diffrax.Dopri5(), 0.0, 1.0, None, y0, p,
                        saveat=diffrax.SaveAt(ts=ts), adjoint=adj, max_steps=MAX_STEPS,
                        stepsize_controller=diffrax.PIDController(rtol=RTOL, atol=ATOL))

            if batching == "shared":
                sol_fn = one
            else:
                def sol_fn(y0, p, one=one):
                    s = jax.vmap(lambda y: one(y, p))(y0)
                    return s

            def fwd(y0, p, sol_fn=sol_fn, batching=batching):
                ys = sol_fn(y0, p).ys
                return jnp.swapaxes(ys, 0, 1) if batching == "vmap" else ys

            def lossgrad(y0, p, fwd=fwd):
                return jax.value_and_grad(lambda p: _loss(fwd(y0, p)))(p)

            def stats(y0, p, sol_fn=sol_fn):
                s = jax.jit(sol_fn)(y0, p)
                out = {"steps": float(np.mean(s.stats["num_accepted_steps"]))}
                try:  # diffrax's RESULTS wraps an int array; its attribute is private
                    out["status"] = int(np.max(np.asarray(s.result._value)))
                except Exception:  # noqa: BLE001
                    pass
                return out

            try:
                rows.append(_time_jax(f"diffrax {adj_name} {batching}", fwd, lossgrad,
                                      (y0, params), ref, repeats, stats))
            except Exception as e:  # noqa: BLE001 - report and go on
                rows.append({"method": f"diffrax {adj_name} {batching} (failed: {e!r:.60})"})
    return rows


def _jax_experimental(y0, params, ref, repeats) -> list[dict[str, Any]]:
    try:
        from jax.experimental.ode import odeint
    except ImportError:
        return [{"method": "jax.experimental.ode (not available)"}]
    import jax
    import jax.numpy as jnp

    ts = jnp.linspace(0.0, 1.0, T_SAVE)

    def fwd(y0, p):
        with jax.default_matmul_precision("highest"):
            return odeint(_mlp_jax, y0, ts, p, rtol=RTOL, atol=ATOL)

    def lossgrad(y0, p):
        return jax.value_and_grad(lambda p: _loss(fwd(y0, p)))(p)

    return [_time_jax("jax.experimental.ode", fwd, lossgrad, (y0, params), ref, repeats)]


def _torch(y0, params, ref, repeats) -> list[dict[str, Any]]:
    try:
        import torch
        import torchdiffeq
    except ImportError:
        return [{"method": "torchdiffeq (not installed)"}]
    import time

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    torch.backends.cuda.matmul.allow_tf32 = False  # the "highest" precision of the JAX rows
    torch.backends.cudnn.allow_tf32 = False

    class Field(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.ws = torch.nn.ParameterList(
                [torch.nn.Parameter(torch.tensor(q["w"], device=dev)) for q in params])
            self.bs = torch.nn.ParameterList(
                [torch.nn.Parameter(torch.tensor(q["b"], device=dev)) for q in params])
            self.nfe = 0

        def forward(self, t, y):
            self.nfe += 1
            h = torch.tanh(y @ self.ws[0] + self.bs[0])
            h = torch.tanh(h @ self.ws[1] + self.bs[1])
            return h @ self.ws[2] + self.bs[2]

    field = Field()
    y = torch.tensor(np.asarray(y0), device=dev)
    ts = torch.linspace(0.0, 1.0, T_SAVE, device=dev)

    def sync():
        if dev == "cuda":
            torch.cuda.synchronize()

    rows = []
    for name, solver in (("odeint", torchdiffeq.odeint),
                         ("odeint_adjoint", torchdiffeq.odeint_adjoint)):
        def fwd(solver=solver):
            with torch.no_grad():
                out = solver(field, y, ts, rtol=RTOL, atol=ATOL, method="dopri5")
            sync()
            return out

        def lossgrad(solver=solver):
            field.zero_grad()
            ys = solver(field, y, ts, rtol=RTOL, atol=ATOL, method="dopri5")
            loss = torch.mean(ys[1:] ** 2)
            loss.backward()
            sync()
            return ys

        field.nfe = 0
        ys = fwd()
        nfe = field.nfe
        if dev == "cuda":
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        lossgrad()
        first = time.perf_counter() - t0
        mem = torch.cuda.max_memory_allocated() / 2**20 if dev == "cuda" else None
        grads = [[field.ws[i].grad.cpu().numpy(), field.bs[i].grad.cpu().numpy()]
                 for i in range(3)]
        # the order of _flat over [{"b", "w"}, ...]: b before w in each layer
        g = np.concatenate([np.concatenate([b.ravel(), w.ravel()]) for w, b in grads])
        rf = C.time_fn(fwd, repeats=max(3, repeats // 2), warmup=1)
        rg = C.time_fn(lossgrad, repeats=max(3, repeats // 2), warmup=0) if first < 5 else \
            {"median_s": first}
        ys_np = ys.cpu().numpy().astype(np.float64)
        rows.append({
            "method": f"torchdiffeq {name} ({dev})", "fwd_ms": rf["median_s"] * 1e3,
            "grad_ms": rg["median_s"] * 1e3, "compile_s": 0.0, "mem_MB": mem,
            "fevals": nfe,
            "y_err": float(np.max(np.abs(ys_np - ref["ys"])) / np.max(np.abs(ref["ys"]))),
            "g_err": float(np.linalg.norm(g - ref["g"]) / np.linalg.norm(ref["g"]))})
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--skip", default="", help="comma list of: diffrax,jaxode,torch,vmap")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--all-vmap", action="store_true",
                   help="also time backsolve and direct under vmap (slow)")
    a = p.parse_args(argv)
    size = C.resolve_size(a.size)
    skip = set(filter(None, a.skip.split(",")))
    import jax

    batch = 1024 if size == "full" else 64
    rng = np.random.default_rng(0)
    params = _params(rng)
    y0 = rng.normal(size=(batch, DIMS[0])).astype(np.float32)
    ref = _reference(y0, params)
    y0j = jax.numpy.asarray(y0)
    pj = jax.tree.map(jax.numpy.asarray, params)

    rows = _ours(y0j, pj, ref, a.repeats, a.all_vmap)
    if "vmap" in skip:
        rows = [r for r in rows if "vmap" not in r["method"]]
    if "diffrax" not in skip:
        rows += _diffrax(y0j, pj, ref, a.repeats)
    if "jaxode" not in skip:
        rows += _jax_experimental(y0j, pj, ref, a.repeats)
    if "torch" not in skip:
        rows += _torch(y0, params, ref, a.repeats)

    def best(prefix):
        vals = [r for r in rows if r["method"].startswith(prefix) and "grad_ms" in r]
        return min(vals, key=lambda r: r["grad_ms"]) if vals else None

    notes = [f"batch {batch}, MLP {DIMS} tanh, {T_SAVE} save times on [0,1], rtol {RTOL}, "
             f"atol {ATOL}, float32, matmul precision highest, max_steps {MAX_STEPS}"]
    ours, dfx = best("ours"), best("diffrax")
    if ours and dfx:
        notes.append(f"fastest ours ({ours['method']}) vs fastest diffrax ({dfx['method']}): "
                     f"fwd x{dfx['fwd_ms'] / ours['fwd_ms']:.2f}, "
                     f"grad x{dfx['grad_ms'] / ours['grad_ms']:.2f}")
    jo = best("jax.experimental")
    for r in rows if jo else []:
        if r["method"].startswith("ours backsolve") and "grad_ms" in r:
            notes.append(f"{r['method']} vs jax.experimental.ode adjoint: grad "
                         f"x{jo['grad_ms'] / r['grad_ms']:.2f}")
    notes += [
        "mem_MB: XLA memory_analysis (temp+args+outputs) of the loss+grad program; torch: "
        "max_memory_allocated",
        "CPU reference run (2 loaded cores, B=64, 2026-12-13): ours checkpoint shared fwd 2.3 ms "
        "/ grad 30.5 ms; diffrax RecursiveCheckpoint 15.6 / 30.5 ms; jax.experimental.ode "
        "11.8 / 387 ms; torchdiffeq 774 / 1515 ms",
        "GPU reference run (H200, B=1024, 2026-12-13): ours checkpoint shared fwd 1.25 ms / grad "
        "4.07 ms; diffrax RecursiveCheckpoint 4.50 / 13.7 ms; jax.experimental.ode 3.82 / 41.9 ms",
    ]
    cols = ["method", "fwd_ms", "grad_ms", "compile_s", "steps", "fevals", "status", "mem_MB",
            "y_err", "g_err"]
    return C.report("ode", rows, a.out, notes=notes, columns=cols)


if __name__ == "__main__":
    main()
