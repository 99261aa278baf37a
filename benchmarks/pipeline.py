"""Where the pipeline's time goes: one F5 budget cell and one F2 schedule, end to end.

``python -m benchmarks.train_throughput --pipeline --out DIR`` writes
``DIR/train_throughput_pipeline.json``: for each cell, the wall time of the experiment's own
``run`` (the paper's methods only, preset ``full``: F5 at one budget with its seeds, F2 with one
exploration schedule and its three seeds), the samples it trained, the effective samples/s,
and the split of the wall time into

* ``compile_s``: the first chunk of every program beyond its steady chunk time (a program
  compiled ahead in a background thread shows up as a short first chunk, and its compilation
  overlapped with the training before it: ``compile_ahead_s`` is that thread's time);
* ``evaluation_s``: the in-program evaluations (every chunk ends in one), timed alone on the
  runs' states after their first chunk, times the chunks;
* ``updates_s``: the gradient updates (replay sampling and priorities included), timed alone
  the same way (a loop of updates, per update), times the updates the chunks made;
* ``steps_s``: the rest of the chunks: acting, the environment, storing;
* ``host_s``: everything outside the chunks: building trainers, picking and rescoring the
  kept snapshots on new episodes, saving, the results files.

The timing wraps :class:`dcjax.parallel.Executor`'s ``chunk`` (it returns the metrics on the
host, so a chunk has finished when it returns) and ``compile``; the standalone timings of
an evaluation and an update run between two chunks and are subtracted from the host time.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dcjax import parallel
from experiments import budget, crosswalk_pareto

F5_BUDGET = 200_000  # a middle budget of F5's seven


class _Recorder:
    """Per executor: chunk seconds, one evaluation's and one update's seconds, samples."""

    def __init__(self):
        self.executors: list[dict] = []
        self.compile_ahead_s = 0.0
        self.side_s = 0.0  # standalone timings, not part of the pipeline's own time

    def entry(self, ex) -> dict:
        for e in self.executors:
            if e["ex"] is ex:
                return e
        e = {"ex": ex, "chunk_s": [], "updates": 0, "eval_s": None, "update_s": None}
        self.executors.append(e)
        return e


def _time(fn, repeats: int = 3) -> float:
    jax.block_until_ready(fn())  # compiled, and warm
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


UPDATES_TIMED = 200  # updates in one standalone program: its dispatch then costs nothing


def _rows_replaced(state, rows):
    return state.replace(buffer=state.buffer.replace(rows=rows))


def _side_timings(ex, state, hparams) -> tuple[float, float]:
    """Seconds of one in-program evaluation and of one gradient update, for every run of
    ``ex`` at once, executed as its chunks are (one vectorised program, or a program per run
    run concurrently). The update is timed as a loop of ``UPDATES_TIMED`` updates, with the
    stored transitions (which an update only reads) outside the loop's carry, as the
    learner does."""
    trainer = ex.trainer

    def evaluation(state, hp):
        return trainer.evaluate(state.key, state.params, hp.q)

    def updates(state, hp):
        rows = state.buffer.rows
        empty = jnp.zeros((0,) + rows.shape[1:], rows.dtype)

        def body(i, s):
            key = jax.random.fold_in(s.key, i)
            new, _ = trainer.update(_rows_replaced(s, rows), hp, key, jnp.bool_(True))
            return _rows_replaced(new, empty)

        return jax.lax.fori_loop(0, UPDATES_TIMED, body, _rows_replaced(state, empty))

    out = []
    for fn in (evaluation, updates):
        if ex.mode == "vmap":
            prog, _ = parallel.program(fn, ex.padded)
            out.append(_time(lambda prog=prog: prog(state, hparams)))
        else:
            single = jax.jit(fn)
            out.append(_time(lambda single=single: parallel.concurrently(single, state, hparams)))
    return out[0], out[1] / UPDATES_TIMED


@contextlib.contextmanager
def _recording():
    rec = _Recorder()
    chunk, compile_ = parallel.Executor.chunk, parallel.Executor.compile

    def timed_chunk(self, state, hparams):
        t0 = time.perf_counter()
        state, metrics = chunk(self, state, hparams)
        e = rec.entry(self)
        e["chunk_s"].append(time.perf_counter() - t0)
        e["updates"] += int(np.sum(metrics["updates"]))
        if e["eval_s"] is None:
            t1 = time.perf_counter()
            e["eval_s"], e["update_s"] = _side_timings(self, state, hparams)
            rec.side_s += time.perf_counter() - t1
        return state, metrics

    def timed_compile(self, keys, hparams):
        t0 = time.perf_counter()
        compile_(self, keys, hparams)
        rec.compile_ahead_s += time.perf_counter() - t0

    parallel.Executor.chunk, parallel.Executor.compile = timed_chunk, timed_compile
    try:
        yield rec
    finally:
        parallel.Executor.chunk, parallel.Executor.compile = chunk, compile_


def _split(rec: _Recorder, wall: float) -> dict:
    chunks_s = compile_s = evaluation_s = updates_s = 0.0
    samples = 0
    programs = []
    for e in rec.executors:
        ex, times = e["ex"], e["chunk_s"]
        steady = float(np.median(times[1:])) if len(times) > 1 else times[0]
        first_extra = max(0.0, times[0] - steady)
        n = len(times)
        per_run_samples = ex.trainer.config.eval_every * ex.num_runs
        # the update count of the real runs; padded runs make the same updates
        updates_per_run = e["updates"] / ex.num_runs
        ev = e["eval_s"] * n
        up = e["update_s"] * updates_per_run
        chunks_s += sum(times)
        compile_s += first_extra
        evaluation_s += ev
        updates_s += up
        samples += per_run_samples * n
        programs.append(
            {
                "runs": ex.num_runs,
                "runs_executed": ex.padded,
                "mode": ex.mode,
                "chunks": n,
                "samples": per_run_samples * n,
                "chunk_s_total": sum(times),
                "first_chunk_s": times[0],
                "steady_chunk_s": steady,
                "evaluation_s_each": e["eval_s"],
                "update_s_each": e["update_s"],
                "updates_per_run": updates_per_run,
            }
        )
    own = wall - rec.side_s
    steps_s = chunks_s - compile_s - evaluation_s - updates_s
    return {
        "wall_s": own,
        "samples": samples,
        "samples_per_s": samples / own,
        "split_s": {
            "compile": compile_s,
            "evaluation": evaluation_s,
            "updates": updates_s,
            "steps": steps_s,
            "host": own - chunks_s,
        },
        "compile_ahead_s (overlapping the chunks)": rec.compile_ahead_s,
        "standalone_timings_s (excluded)": rec.side_s,
        "programs": programs,
    }


def f5_cell(out: Path, seeds: int | None = None, preset: str = "full") -> dict:
    """F5's paper methods at one budget (``F5_BUDGET``, or the preset's last), ``preset``'s
    settings otherwise."""
    name = "_pipeline_benchmark"
    base = budget.PRESETS[preset]
    one = F5_BUDGET if F5_BUDGET in base["budgets"] else base["budgets"][-1]
    budget.PRESETS[name] = {**base, "budgets": [one]}
    try:
        with _recording() as rec:
            t0 = time.perf_counter()
            budget.run(out, name, seeds=seeds, extensions=False)
            wall = time.perf_counter() - t0
    finally:
        del budget.PRESETS[name]
    return {"cell": f"F5, budget {one}, paper methods ({preset})", **_split(rec, wall)}


def f2_schedule(out: Path, preset: str = "full") -> dict:
    """F2's paper methods with one exploration schedule (the preset's seeds per schedule)."""
    with _recording() as rec:
        t0 = time.perf_counter()
        crosswalk_pareto.run(out, preset, configs=1, extensions=False)
        wall = time.perf_counter() - t0
    return {"cell": f"F2, one schedule, paper methods ({preset})", **_split(rec, wall)}


def rows(seeds: int | None = None, preset: str = "full") -> list[dict]:
    """Both cells, each in a fresh folder (nothing resumed), printed as they finish."""
    out = []
    for cell in ("f5", "f2"):
        with tempfile.TemporaryDirectory() as tmp:
            if cell == "f5":
                row = f5_cell(Path(tmp), seeds, preset)
            else:
                row = f2_schedule(Path(tmp), preset)
        split = ", ".join(f"{k} {v:.0f} s" for k, v in row["split_s"].items())
        print(
            f"{row['cell']}: {row['wall_s']:.0f} s, {row['samples']:,} samples, "
            f"{row['samples_per_s']:,.0f} samples/s ({split})",
            flush=True,
        )
        out.append(row)
    return out
