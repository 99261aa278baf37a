"""Training throughput: samples per second of whole DQN runs, updates included.

``python -m benchmarks.train_throughput --out DIR`` writes ``DIR/train_throughput.json``:

* the crosswalk DQN of the paper (10 pedestrians, k = 4: 88 inputs, 4 x 32 dueling, batch 32,
  train_freq 4, prioritized replay of 400k) with 1 run, and with 5 runs in both sweep modes
  (``map``: every run its own program, the five executed concurrently, bit-identical per run;
  ``vmap``: one vectorised program split over the devices), at the commands' 16 parallel
  environments and, for five vmapped runs, at ``--wide-num-envs`` (80): the same
  update-to-sample ratio, with the per-step work of acting and storing shared by more samples;
* the single-boat fisheries DQN (1 x 16);
* in child processes (XLA reads its settings once, when it starts): the setting for a single
  run, one device with one XLA thread (``DCJAX_CPU_DEVICES=1 DCJAX_CPU_THREADS=1``; see
  ``devices.use_cpu_cores``); the map mode's five runs with one XLA thread per run
  (``DCJAX_CPU_THREADS=5``: XLA's CPU thread pool is shared by all running programs, and five
  programs on two threads measured slower than on five); and the opt-in faster code for small
  networks (``DCJAX_UNROLL_THRESHOLD=50``, which rounds differently), see ``_PARTS``.

``--pipeline`` times the pipeline instead (``DIR/train_throughput_pipeline.json``): one F5
budget cell and one F2 schedule end to end, with the split of their wall time between
compilation, training steps, updates, in-program evaluation and host work
(:mod:`benchmarks.pipeline`).

Where the time goes, for one crosswalk run: the environment alone with random actions, and the
cost of one gradient update (replay sampling and priority updates included) from the
difference with a run making one update per vector step instead of four. Timings are medians
of ``--repeats`` chunks after compilation; the settings of a task take turns chunk by chunk
(the 2-core machine's speed drifts by tens of percent over minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import pipeline
from benchmarks.env_throughput import jax_throughput
from dcjax import devices, dqn, parallel, presets, resume, sweep
from dcjax.networks import mlp_qmodel
from envs_jax import crosswalk as cw
from envs_jax.fisheries import Fisheries, single_boat
from experiments.common import machine, out_dir, positive_int, use_all_cores, write_json
from experiments.crosswalk_problem import example_observation, history_env


def _time_settings(settings, repeats: int) -> list[dict]:
    """Chunk timings of every (trainer, runs, mode) in ``settings``, as sweep.run executes
    them (vmap: padded to a multiple of the devices, split over them). The settings' chunks
    take turns, so that their ratios hold while the machine's speed drifts."""
    hp1 = dqn.HParams(lr=1e-4, exploration_fraction=0.5, eps_end=0.01)
    cases = []
    for trainer, runs, mode in settings:
        ex = parallel.Executor(trainer, runs, mode)
        keys = ex.spread(sweep.run_keys(list(range(runs))))
        hp = ex.spread(sweep.stack([hp1] * runs))
        state = ex.init(keys, hp)
        t0 = time.perf_counter()
        state, m = ex.chunk(state, hp)
        cases.append(
            {
                "ex": ex,
                "hp": hp,
                "state": state,
                "m": m,
                "times": [],
                "compile_s": time.perf_counter() - t0,
            }
        )
    for _ in range(repeats):
        for case in cases:
            t0 = time.perf_counter()
            case["state"], case["m"] = case["ex"].chunk(case["state"], case["hp"])
            case["times"].append(time.perf_counter() - t0)  # metrics on the host: done
    rows = []
    for (trainer, runs, mode), case in zip(settings, cases, strict=True):
        ex, median = case["ex"], float(np.median(case["times"]))
        samples = trainer.config.eval_every * runs
        rows.append(
            {
                "runs": runs,
                "devices": 1 if ex.mesh is None else ex.mesh.size,
                "runs_executed": ex.padded,
                "mode": mode,
                "samples_per_chunk": samples,
                "median_chunk_s": median,
                "samples_per_s": samples / median,
                "chunk_s": case["times"],
                "first_chunk_s (compile + run)": case["compile_s"],
                "updates_per_chunk_per_run": int(np.asarray(case["m"]["updates"]).reshape(-1)[0]),
            }
        )
    return rows


def crosswalk_trainer(num_envs: int, chunk: int, eval_episodes: int, train_freq: int = 4):
    env = history_env()
    tp, ep = cw.train(), cw.evaluation()
    qmodel = mlp_qmodel(example_observation(tp), 4, presets.CROSSWALK_HIDDEN["dqn"], dueling=True)
    config = presets.crosswalk_config(
        chunk * 100,
        num_envs=num_envs,
        eval_every=chunk,
        eval_episodes=eval_episodes,
        train_freq=train_freq,
        train_start=0,  # learning from the first vector step: every timed chunk is steady
    )
    return dqn.make_train(config, env, qmodel, tp, ep)


def env_only(num_envs: int, steps: int, repeats: int) -> float:
    """Seconds per vector step of the k = 4 crosswalk with random actions and auto-reset."""
    row = jax_throughput(history_env(), cw.train(), num_envs, steps, repeats)
    return row["median_s"] / steps


def _rows(task: str, trainers: dict, repeats: int, settings) -> list[dict]:
    """One row per (runs, mode, num_envs) in ``settings`` (timed in turns), printed;
    ``trainers`` maps num_envs to the trainer."""
    timings = _time_settings([(trainers[n], runs, mode) for runs, mode, n in settings], repeats)
    rows = []
    for (_, _, n), timing in zip(settings, timings, strict=True):
        row = {
            "task": task,
            "num_envs": n,
            "xla_cpu_threads": devices.cpu_threads(),
            "llvm_unroll_threshold": devices.unroll_threshold(),
            **timing,
        }
        rows.append(row)
        runs, mode = row["runs"], row["mode"]
        print(
            f"{task}, {n} envs, {runs} run(s), {mode}, {row['devices']} device(s), "
            f"{row['xla_cpu_threads']} thread(s), unroll threshold "
            f"{row['llvm_unroll_threshold']}: {row['samples_per_s']:,.0f} samples/s",
            flush=True,
        )
    return rows


def _crosswalk_rows(chunk: int, repeats: int, settings) -> list[dict]:
    """``settings``: (runs, mode, num_envs) tuples."""
    trainers = {n: crosswalk_trainer(n, chunk, eval_episodes=10) for _, _, n in settings}
    return _rows("crosswalk DQN (88 inputs, 4 x 32, PER)", trainers, repeats, settings)


def _fisheries_rows(n: int, repeats: int, run_counts) -> list[dict]:
    env, params = Fisheries(), single_boat()
    obs, _ = env.reset(jax.random.key(0), params)
    qmodel = mlp_qmodel(obs, 4, presets.FISHERIES_HIDDEN, heads=(1,))
    fconfig = presets.fisheries_config(
        100 * 10_000, num_envs=n, train_start=0, eval_every=10_000, eval_episodes=10
    )
    trainer = dqn.make_train(fconfig, env, qmodel, params)
    settings = [(runs, "map", n) for runs in run_counts]
    return _rows("fisheries single-boat DQN (1 x 16, PER)", {n: trainer}, repeats, settings)


# Rows timed with other XLA settings, which XLA reads once when it starts, hence each in its
# own process: part -> (environment variables for devices.use_cpu_cores, crosswalk (runs, mode,
# num_envs) settings with None for --num-envs and "wide" for --wide-num-envs, fisheries run
# counts).
_PARTS = {
    "one-thread": (
        {"DCJAX_CPU_DEVICES": "1", "DCJAX_CPU_THREADS": "1"},
        ((1, "map", None), (5, "vmap", None)),
        (1,),
    ),
    # map mode: one XLA thread per run
    "thread-per-run": ({"DCJAX_CPU_THREADS": "5"}, ((5, "map", None),), (5,)),
    # the opt-in faster code for small networks (it rounds differently: devices.use_cpu_cores)
    "short-unrolling": (
        {"DCJAX_UNROLL_THRESHOLD": "50"},
        ((5, "vmap", None), (5, "vmap", "wide")),
        (1,),
    ),
    "short-unrolling-one-thread": (
        {"DCJAX_CPU_DEVICES": "1", "DCJAX_CPU_THREADS": "1", "DCJAX_UNROLL_THRESHOLD": "50"},
        ((1, "map", None),),
        (),
    ),
}


def _part_settings(args, part: str) -> list[tuple]:
    sizes = {None: args.num_envs, "wide": args.wide_num_envs}
    return [(runs, mode, sizes[n]) for runs, mode, n in _PARTS[part][1]]


def _child_rows(args, part: str) -> list[dict]:
    """The rows of ``part`` (see ``_PARTS``), timed by a child process."""
    env = {**os.environ, **_PARTS[part][0]}
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "benchmarks.train_throughput", "--out", tmp]
        cmd += ["--num-envs", str(args.num_envs), "--wide-num-envs", str(args.wide_num_envs)]
        cmd += ["--chunk", str(args.chunk)]
        cmd += ["--repeats", str(args.repeats), "--part", part]
        subprocess.run(cmd, env=env, check=True)
        return json.loads((Path(tmp) / "rows.json").read_text())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.train_throughput",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=out_dir, required=True)
    parser.add_argument("--num-envs", type=positive_int, default=16, help="as the commands")
    parser.add_argument(
        "--wide-num-envs",
        type=positive_int,
        default=80,
        help="a wider setting of the same speed knob, for five vmapped runs",
    )
    parser.add_argument("--chunk", type=positive_int, default=20_000, help="samples per chunk")
    parser.add_argument("--repeats", type=positive_int, default=5)
    parser.add_argument(
        "--skip-children",
        action="store_true",
        help="omit the rows of other XLA settings (one device with one thread; a thread per "
        "run; the shorter unrolling)",
    )
    parser.add_argument(
        "--pipeline",
        action="store_true",
        help="time one F5 budget cell and one F2 schedule end to end instead (minutes)",
    )
    parser.add_argument(
        "--pipeline-seeds", type=positive_int, default=None, help="F5's seeds (default: full's)"
    )
    parser.add_argument("--part", choices=list(_PARTS), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.pipeline:
        out = args.out / "train_throughput_pipeline.json"
        payload = {
            "rows": pipeline.rows(args.pipeline_seeds),
            "machine": machine(),
            "jax_devices": [str(d) for d in jax.devices()],
            "code_version": resume.code_version(),
        }
        write_json(out, payload)
        print(f"wrote {out}")
        return
    n, chunk = args.num_envs, args.chunk

    for size in (n, args.wide_num_envs):  # the learner's own checks, before any compilation
        try:
            presets.crosswalk_config(chunk * 100, num_envs=size, eval_every=chunk, train_start=0)
        except ValueError as err:
            parser.error(f"--num-envs / --wide-num-envs {size}, --chunk {chunk}: {err}")
    if args.part is not None:  # a child of _child_rows
        rows = _crosswalk_rows(chunk, args.repeats, _part_settings(args, args.part))
        if _PARTS[args.part][2]:
            rows += _fisheries_rows(n, args.repeats, _PARTS[args.part][2])
        write_json(args.out / "rows.json", rows)
        return

    wide = args.wide_num_envs
    settings = ((1, "map", n), (5, "map", n), (5, "vmap", n), (5, "vmap", wide))
    rows = _crosswalk_rows(chunk, args.repeats, settings)

    # Where the time goes (one run). Updates are masked, never skipped (a conditional would
    # copy the replay buffer), so learning cannot simply be switched off: instead the same
    # run with one update per vector step (train_freq = num_envs) gives the cost of an update
    # by difference, and the environment is timed alone.
    steps = chunk // n
    full = crosswalk_trainer(n, chunk, 10)
    few = crosswalk_trainer(n, chunk, 10, train_freq=n)
    pair = _time_settings([(full, 1, "map"), (few, 1, "map")], args.repeats)
    total = pair[0]["median_chunk_s"] / steps
    one_update = pair[1]["median_chunk_s"] / steps
    updates = max(1, n // 4)
    per_update = (total - one_update) / (updates - 1) if updates > 1 else float("nan")
    env_s = env_only(n, steps, args.repeats)
    breakdown = {
        "vector_step_us": 1e6 * total,
        "env_steps_us": 1e6 * env_s,
        "gradient_update_us_each (replay sampling and priorities included)": 1e6 * per_update,
        "updates_per_vector_step": updates,
        "acting_storing_and_rest_us": 1e6 * (total - env_s - updates * per_update),
        "note": f"per vector step of {n} samples; a chunk includes one 10-episode evaluation",
    }
    print({k: round(v, 1) if isinstance(v, float) else v for k, v in breakdown.items()})

    rows += _fisheries_rows(n, args.repeats, (1, 5))
    if not args.skip_children:
        for part in _PARTS:
            rows += _child_rows(args, part)

    out = args.out / "train_throughput.json"
    write_json(
        out,
        {
            "rows": rows,
            "crosswalk_breakdown": breakdown,
            "machine": machine(),
            "jax_devices": [str(d) for d in jax.devices()],
            "dtype": str(jnp.zeros(1).dtype),
        },
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    use_all_cores()
    main()
