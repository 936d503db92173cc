"""`contactjax control`: closed-loop control episodes, their results and report.

    contactjax control (--run RUN_DIR ... | --model oracle|none|random ...) [--task push,...]
        [--planner cem,mppi,...] [--episodes N] [--seed S] [--out DIR]
        [--preset quick|paper] [--config FILE] [--set PATH=VALUE] [--batch B] [--gifs G]
        [--horizon T] [--action-repeat R] [--samples N] [--elites K] [--iterations I]
        [--grad-iterations G] [--time-limit FRAMES] [--goal-frames FRAMES]
        [--checkpoint latest|best] [--no-progress]

Every model x planner x task setup runs the task's seeded evaluation set (TaskConfig) and
writes, under --out:

    episodes/<model>__<planner>__<task>/ep_00000.json    one per finished episode (atomic)
    episodes/<...>/setup.json, batches.json              the settings; per-batch timings
    gifs/<model>__<planner>__<task>/ep_00000.gif         the first --gifs episodes
    results.json, report.md, success_vs_time.png         all setups found under --out

A rerun resumes: finished episodes are kept, the rest run (a setup directory that holds other
settings is an error). A learned model is anything `contactjax.load(RUN)` loads; its run's
config.json gives the environment (sim, render, K). `--model` adds the non-learned
controllers: oracle (the sampling planners with MJX as the model: MJX's solver has no
reverse-mode gradient, so it skips grad and cem_grad), none (hold still), random. They use
the first run's environment, or --preset's (or --config's, with --set) when no run is given,
so all setups of one call face the same episodes.

--preset (default quick, as for every command) also sizes the run: `CONTROL_PRESETS` holds, for
each of `config.PRESETS`' names, the episodes, time limit, batch, GIFs and planner it gives;
each flag (--episodes, --horizon, ...) overrides one of them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm.auto import tqdm

from contactjax._args import UsageError, as_usage_errors, positive_int, seed_int
from contactjax._figures import write_gif
from contactjax._files import atomic_write_text
from contactjax.config import PLANNERS, TASKS, Config, PlannerConfig, TaskConfig, resolve, to_dict
from contactjax.control import closed_loop, diagnose, report, tasks
from contactjax.control import env as envlib
from contactjax.control.closed_loop import GRADIENT_PLANNERS
from contactjax.model import api
from contactjax.model.model import ModelSpec

BASELINES = {"oracle": "oracle", "none": "hold", "random": "random"}


@dataclasses.dataclass(frozen=True)
class ControlPreset:
    """What `--preset NAME` gives `contactjax control` besides the environment's Config.

    Fields:
      episodes, time_limit_frames: the TaskConfig fields of every task's evaluation set.
      batch: episodes run together; gifs: episodes per setup written as GIFs.
      planner: the PlannerConfig of learned models and the baselines (its kind is set per
        setup); oracle: the oracle's (None: the same).
    """

    episodes: int
    time_limit_frames: int
    batch: int
    gifs: int
    planner: PlannerConfig
    oracle: PlannerConfig | None = None


# One entry per `config.PRESETS` name (tests/control/test_control_cli.py checks it), so that
# --preset picks the environment (config.preset) and these sizes together.
CONTROL_PRESETS = {
    # a few short episodes with small planners, minutes on a 2-core CPU
    "quick": ControlPreset(episodes=4, time_limit_frames=60, batch=4, gifs=1,
                           planner=PlannerConfig(horizon=4, action_repeat=3, samples=32,
                                                 elites=4, iterations=3, grad_iterations=5)),
    # the full evaluation sets, for the models of the cpu preset: the planner tuned on their
    # latents (closed_loop.LATENT_PLANNER), the oracle's tuned on MJX (ORACLE_PLANNER)
    "cpu": ControlPreset(episodes=TaskConfig().episodes,
                         time_limit_frames=TaskConfig().time_limit_frames, batch=16, gifs=2,
                         planner=closed_loop.LATENT_PLANNER, oracle=closed_loop.ORACLE_PLANNER),
    # TaskConfig's and PlannerConfig's own defaults
    "paper": ControlPreset(episodes=TaskConfig().episodes,
                           time_limit_frames=TaskConfig().time_limit_frames, batch=16, gifs=2,
                           planner=PlannerConfig()),
}


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """How every setup of one `contactjax control` call runs.

    Fields:
      out: the output directory.
      seed: the planners' noise seed (the evaluation sets' is TaskConfig.seed).
      planner: the PlannerConfig (its kind is set per setup); oracle: the oracle's.
      batch: episodes run together; gifs: episodes per setup written as GIFs (the first ones).
    """

    out: Path
    seed: int
    planner: PlannerConfig
    oracle: PlannerConfig
    batch: int
    gifs: int

    def planner_of(self, setup: Setup) -> PlannerConfig:
        """The PlannerConfig a setup runs (the baselines use only its frames per replan)."""
        p = self.oracle if setup.kind == "oracle" else self.planner
        return p if setup.planner == "-" else dataclasses.replace(p, kind=setup.planner)


def _choices(allowed: tuple[str, ...], what: str):
    def parse(text: str) -> tuple[str, ...]:
        names = tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
        bad = [n for n in names if n not in allowed]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"unknown {what} {bad or text!r}; expected a "
                                             f"comma-separated subset of {list(allowed)}")
        return names

    return parse


def add_control_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the arguments of `contactjax control` to `parser` (a sub-parser whose parents give
    the shared --preset, --config and --set: `cli.config_options`); returns it."""
    parser.add_argument("--run", action="append", default=[], type=str, metavar="RUN",
                        help="a trained model (a run directory, or a name contactjax.load "
                             "knows); repeatable")
    parser.add_argument("--model", action="append", default=[], choices=sorted(BASELINES),
                        help="a non-learned controller: oracle (MJX as the model), none (hold "
                             "still), random; repeatable")
    parser.add_argument("--task", type=_choices(TASKS, "task(s)"), default=("push",),
                        help=f"comma-separated tasks from {','.join(TASKS)} (default push)")
    parser.add_argument("--planner", type=_choices(PLANNERS, "planner(s)"), default=("cem",),
                        help=f"comma-separated planners from {','.join(PLANNERS)} (default cem)")
    parser.add_argument("--episodes", type=positive_int, default=None,
                        help="episodes of each evaluation set (default: --preset's; quick 4, "
                             "paper 100)")
    parser.add_argument("--seed", type=seed_int, default=0,
                        help="seed of the evaluation sets and the planners' noise")
    parser.add_argument("--out", type=Path, default=Path("runs/control"),
                        help="output directory (default runs/control)")
    parser.add_argument("--checkpoint", choices=("latest", "best"), default="latest",
                        help="which checkpoint of each run to load")
    parser.add_argument("--batch", type=positive_int, default=None,
                        help="episodes run together (default: --preset's; quick 4, paper 16)")
    parser.add_argument("--gifs", type=int, default=None,
                        help="episodes per setup written as GIFs (default: --preset's; quick 1, "
                             "paper 2)")
    for name, what in (("horizon", "planned actions"), ("action-repeat", "frames per action"),
                       ("samples", "CEM/MPPI samples"), ("elites", "CEM/MPPI elites"),
                       ("iterations", "CEM/MPPI iterations"),
                       ("grad-iterations", "gradient steps"),
                       ("time-limit", "episode length in frames"),
                       ("goal-frames", "frames of the push (or random controls) that makes "
                                       "each goal")):
        parser.add_argument(f"--{name}", type=positive_int, default=None,
                            help=f"{what} (default: --preset's)")
    parser.add_argument("--coverage", type=float, default=None, metavar="SHARE",
                        help="push_pose: success when the object covers this share of the goal "
                             "footprint's area (Push-T's rule: 0.95; objects of upright boxes, "
                             "e.g. --set sim.objects.0.kind=compound --set "
                             "sim.objects.0.shape=T)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


# ---------------------------------------------------------------------------- settings


@dataclasses.dataclass(frozen=True)
class Setup:
    """One model x planner x task: name (directory), model (display), model_kind, kind
    (closed_loop.Controller.kind), planner (kind or "-"), task (TaskConfig)."""

    name: str
    model: str
    model_kind: str
    kind: str
    planner: str
    task: Any


def _settings(args: argparse.Namespace) -> tuple[RunSettings, dict[str, Any]]:
    """(the RunSettings, the TaskConfig fields every task gets) of the arguments: --preset's
    CONTROL_PRESETS entry, each flag given replacing one of its values."""
    base = CONTROL_PRESETS[args.preset]
    flags = {"horizon": args.horizon, "action_repeat": args.action_repeat,
             "samples": args.samples, "elites": args.elites, "iterations": args.iterations,
             "grad_iterations": args.grad_iterations}
    given = {k: v for k, v in flags.items() if v is not None}
    planner = dataclasses.replace(base.planner, **given)
    oracle = dataclasses.replace(base.oracle or base.planner, **given)
    task = {"seed": args.seed,
            "episodes": args.episodes if args.episodes is not None else base.episodes,
            "time_limit_frames": (args.time_limit if args.time_limit is not None
                                  else base.time_limit_frames)}
    if args.goal_frames is not None:
        task["goal_frames"] = args.goal_frames
    if args.coverage is not None:
        task["coverage"] = args.coverage
    gifs = args.gifs if args.gifs is not None else base.gifs
    if gifs < 0:
        raise ValueError(f"--gifs: expected an integer >= 0, got {gifs}")
    run = RunSettings(out=args.out, seed=args.seed, planner=planner, oracle=oracle,
                      batch=args.batch if args.batch is not None else base.batch, gifs=gifs)
    return run, task


def _load_learned(run: str, which: str) -> tuple[Any, Any, str]:
    """(Model, its Config, name) of a --run (a run directory or a shipped model's name): the
    model and the config.json beside it."""
    model = api.load(run, which)
    config = Config.load(api.run_directory(run) / api.CONFIG_FILE)
    if ModelSpec.from_config(config).frame_shape != tuple(model.frame_shape):
        raise ValueError(f"--run {run}: the model's frames {tuple(model.frame_shape)} do not "
                         f"match the environment's {ModelSpec.from_config(config).frame_shape}")
    name = Path(run).name or str(run)
    return model, config, name


def _env_config(learned: list[tuple[Any, Any, str]], fallback: Any) -> Any:
    """The one environment every setup shares: the first run's (runs must agree on frames,
    sim, render and K)."""
    if not learned:
        return fallback
    model0, first, name0 = learned[0]
    for model, c, name in learned[1:]:
        if tuple(model.frame_shape) != tuple(model0.frame_shape):
            raise ValueError(f"--run {name}: its frames {tuple(model.frame_shape)} (K, H, W, C) "
                             f"do not match those of --run {name0}, "
                             f"{tuple(model0.frame_shape)}; control them in separate calls")
        if (c.sim, c.render, c.data.K, c.data.stride) != (first.sim, first.render, first.data.K,
                                                          first.data.stride):
            raise ValueError(f"--run {name}: trained on another scene than --run {name0} (sim, "
                             "render, data.K or data.stride differ); control them in separate "
                             "calls")
    return first


def _setups(task_names: Sequence[str], planners: Sequence[str], baselines: Sequence[str],
            learned: list[tuple[Any, Any, str]], task_over: dict) -> list[Setup]:
    """Every (model, planner, task) of the arguments: each learned model with each planner,
    then each --model baseline (the oracle with the sampling planners only)."""
    out = []
    for t in task_names:
        task = TaskConfig(name=t, **task_over)
        for model, _, name in learned:
            for p in planners:
                out.append(Setup(f"{name}__{p}__{t}", name, model.spec.model.kind, "latent", p,
                                 task))
        for m in baselines:
            kind = BASELINES[m]
            # MJX has no reverse-mode gradient: the oracle runs the sampling planners only
            mine = tuple(p for p in planners if p not in GRADIENT_PLANNERS)
            for p in (mine if kind == "oracle" else ("-",)):
                out.append(Setup(f"{m}__{p if p != '-' else 'none'}__{t}", m, kind, kind, p,
                                 task))
    return out


# ---------------------------------------------------------------------------- running


def _setup_record(setup: Setup, ctrl: Any, env_config: Any) -> dict:
    return {"model": setup.model, "model_kind": setup.model_kind, "planner": setup.planner,
            "task": setup.task.name, "task_config": to_dict(setup.task),
            "planner_config": to_dict(ctrl.planner) if setup.planner != "-" else None,
            "cost_config": to_dict(ctrl.cost), "time_limit_s":
                setup.task.time_limit_frames * env_config.sim.frame_dt,
            "frames_per_replan": ctrl.planner.frames_per_replan,
            "env": {"sim": to_dict(env_config.sim), "render": to_dict(env_config.render),
                    "K": env_config.data.K, "stride": env_config.data.stride}}


def _check_setup_file(d: Path, record: dict) -> None:
    f = d / "setup.json"
    if f.is_file():
        old = json.loads(f.read_text())
        if old != json.loads(json.dumps(record)):
            raise UsageError(f"--out: {d} holds episodes of other settings ({f}); use another "
                             "--out or remove that directory")
    else:
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_text(f, json.dumps(record, indent=2))


def _run_setup(setup: Setup, env: Any, episodes: Any, model: Any, run: RunSettings,
               bar: Any) -> None:
    """Runs the missing episodes of one setup, batch by batch, writing each when done."""
    ctrl = closed_loop.Controller(kind=setup.kind, task=setup.task,
                                  planner=run.planner_of(setup))
    d = run.out / "episodes" / setup.name
    _check_setup_file(d, _setup_record(setup, ctrl, env.config))
    todo = [i for i in range(setup.task.episodes) if not (d / f"ep_{i:05d}.json").is_file()]
    bar.update(setup.task.episodes - len(todo))
    timings = _finished_batches(d)
    for start in range(0, len(todo), run.batch):
        idx = np.asarray(todo[start:start + run.batch])
        eps = tasks.take(episodes, idx)
        n_gifs = int(np.sum(idx < run.gifs))
        out = closed_loop.run_episodes(
            env, ctrl, eps, jax.random.fold_in(jax.random.key(run.seed), 1), model=model,
            video=n_gifs,
            on_step=lambda r: bar.set_postfix_str(f"{setup.name} step {r}/{ctrl.n_replans}"))
        frame_ms = 1e3 * ctrl.planner.frames_per_replan * env.frame_dt  # one per replanning
        for j, i in enumerate(idx[:n_gifs]):
            frames = report.episode_frames(out.video, j, np.asarray(eps.goal_mask_m[j]),
                                           np.asarray(eps.goal_mask_e[j]), setup.task.name)
            write_gif(run.out / "gifs" / setup.name / f"ep_{i:05d}.gif", frames,
                      frame_ms=frame_ms, scale=max(1, 128 // env.config.render.width))
        timings.append({"batch": len(idx), "plan_ms": out.plan_ms,
                        "compile_s": out.compile_s, "episodes": idx.tolist()})
        atomic_write_text(d / "batches.json", json.dumps(timings))
        for rec in out.records:
            atomic_write_text(d / f"ep_{rec['index']:05d}.json", json.dumps(rec))
        bar.update(len(idx))


def _read_json(path: Path, default: Any) -> Any:
    return json.loads(path.read_text()) if path.is_file() else default


def _finished_batches(d: Path) -> list[dict]:
    """The timings in d/batches.json of batches whose episodes were all written. A batch's
    timing is written before its episodes, so one cut off (killed) in between is dropped here
    and runs again: every episode is counted once."""
    return [t for t in _read_json(d / "batches.json", [])
            if all((d / f"ep_{i:05d}.json").is_file() for i in t["episodes"])]


def collect(out: Path) -> list[dict]:
    """The summaries of every setup directory under out/episodes (complete or not); a learned
    model's also sorts its failures (control/diagnose.py) against the oracle's episodes of the
    same task (its CEM setup's, else any planner's)."""
    found = []
    for d in sorted((out / "episodes").glob("*/")):
        setup = _read_json(d / "setup.json", None)
        records = [json.loads(p.read_text()) for p in sorted(d.glob("ep_*.json"))]
        if setup is not None and records:
            found.append((d, setup, records))
    summaries = []
    for d, setup, records in found:
        keep = {k: setup[k] for k in ("model", "model_kind", "planner", "task", "time_limit_s",
                                      "frames_per_replan")}
        s = report.summarize(records, _finished_batches(d), keep)
        s["complete"] = len(records) == setup["task_config"]["episodes"]
        if setup["model_kind"] not in BASELINES.values():
            oracle = _oracle_successes(found, setup)
            tol = setup["task_config"]["pos_tol_m"]
            s["failure_classes"] = diagnose.classify(records, oracle, tol)
            s["oracle_episodes"] = len(oracle)
            s["model_predicted_success"] = sum(
                1 for r in records
                if r.get("model_goal_err_m") is not None and r["model_goal_err_m"] <= tol)
        summaries.append(s)
    return summaries


def _oracle_successes(found: list, setup: dict) -> dict[int, bool]:
    """{episode index: success} of the oracle on the same task settings as `setup`."""
    same = [(o["planner"] != "cem", recs) for _, o, recs in found
            if o["model_kind"] == "oracle" and o["task_config"] == setup["task_config"]]
    if not same:
        return {}
    return {r["index"]: bool(r["success"]) for r in min(same, key=lambda x: x[0])[1]}


def control_command(args: argparse.Namespace) -> int:
    """Runs `contactjax control`; returns 0.

    Raises:
      UsageError: bad arguments or settings, runs that cannot be loaded or do not share one
        environment, an --out of other settings (the CLI prints one line).
    """
    # everything up to the first episode checks what the user gave
    with as_usage_errors():
        if not args.run and not args.model:
            raise ValueError("give --run RUN (a trained model) and/or --model "
                             "oracle|none|random")
        run, task_over = _settings(args)
        if (args.overrides or args.config is not None) and args.run:
            raise ValueError("--set and --config change the environment of --model only; "
                             "with --run the environment is the run's (its config.json)")
        fallback = resolve(args.preset, args.config, args.overrides)
        learned = [_load_learned(r, args.checkpoint) for r in args.run]
        names = [n for _, _, n in learned]
        if len(set(names)) != len(names):
            raise ValueError(f"--run: two runs share a name {names}; give distinct "
                             f"directories")
        env_config = _env_config(learned, fallback)
        setups = _setups(args.task, args.planner, args.model, learned, task_over)
        if not setups:
            raise ValueError(f"--planner {','.join(args.planner)}: the oracle runs the "
                             "sampling planners only (cem, mppi): nothing to run")
    env = envlib.make_env(env_config)
    models = {n: m for m, _, n in learned}
    total = sum(s.task.episodes for s in setups)
    bar = tqdm(total=total, unit="episode", desc="control", disable=args.no_progress)
    sets: dict[Any, Any] = {}
    for s in setups:
        if s.task not in sets:
            bar.set_postfix_str(f"goals for {s.task.name}")
            sets[s.task] = tasks.evaluation_set(env, s.task)
        bar.set_postfix_str(s.name)
        _run_setup(s, env, sets[s.task], models.get(s.model), run, bar)
    bar.close()
    summaries = collect(args.out)
    path = report.write_report(args.out, summaries, notes=[
        f"Environment: {env_config.render.width}x{env_config.render.height} frames, K = "
        f"{env_config.data.K}, frame interval {env_config.sim.frame_dt * 1e3:.0f} ms."])
    for s in summaries:
        lo, hi = s["success_rate_ci95"]
        print(f"{report.label(s)}: success {s['successes']}/{s['episodes']} "
              f"({s['success_rate']:.2f}, 95% [{lo:.2f}, {hi:.2f}])"
              + ("" if s["complete"] else " (incomplete)"), file=sys.stdout)
    print(f"report: {path}")
    return 0


__all__ = ["CONTROL_PRESETS", "ControlPreset", "RunSettings", "add_control_arguments", "collect",
           "control_command"]
