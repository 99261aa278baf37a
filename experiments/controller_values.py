"""The rule-based controller's Q^pi for a set of seeds, trained once and saved, as the frozen
low-fidelity value of ``controller_correction`` (``experiments.crosswalk_methods``).

One vmapped program trains every seed's policy evaluation; its snapshots every
``snapshot_every`` samples are the evaluations of that many samples (the evaluation has no
schedule that depends on its length), so F5's budgets share one run per seed. Each snapshot is
saved as ``DIR/checkpoints/<name>_<samples>_seed<seed>.npz``; a rerun that finds them all
reloads them instead of training.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from dcjax import checkpoint, sweep
from envs_jax import crosswalk as cw
from envs_jax.crosswalk_controller import RuleBasedController
from experiments import crosswalk_methods as cm


@dataclasses.dataclass(frozen=True)
class ControllerValues:
    """Where each snapshot's checkpoints are, seed by seed (relative to the output folder),
    and the training's wall time (0 when reloaded)."""

    checkpoints: dict[int, list[str]]  # samples -> one path per seed
    wall_time_s: float

    def params(self, out: Path, samples: int) -> list:
        """The Q^pi parameters of every seed at ``samples``."""
        template = jax.eval_shape(cm.model("controller_qpi")[0].init, jax.random.key(0))
        return [checkpoint.restore(out / p, template)[0] for p in self.checkpoints[samples]]


def controller_values(
    out: Path,
    name: str,
    seeds: list[int],
    samples: int,
    snapshot_every: int = 0,
    env: str = cw.DEFAULT_ENV,
    **overrides,
) -> ControllerValues:
    """Train (or reload) the controller's Q^pi for every seed, ``samples`` long, keeping the
    parameters every ``snapshot_every`` samples (0: at the end only). ``overrides``: fields of
    ``policy_evaluation.EvaluationConfig`` (a test's smaller buffer)."""
    evaluation = cm.controller_evaluation(samples, env, snapshot_every, **overrides)
    config = evaluation.config
    rel = {
        b: [f"checkpoints/{name}_{b}_seed{s}.npz" for s in seeds] for b in config.snapshot_samples
    }
    if all((out / p).exists() for paths in rel.values() for p in paths):
        return ControllerValues(rel, 0.0)
    _, network = cm.model("controller_qpi", None, env)
    init = jax.jit(jax.vmap(evaluation.init))
    segment = jax.jit(jax.vmap(evaluation.segment), donate_argnums=0)
    t0 = time.perf_counter()
    carry = init(sweep.run_keys(seeds))
    progress = tqdm(config.snapshot_samples, desc=name, unit="snapshot")
    for b in progress:
        carry, (flat, metrics) = segment(carry)
        flat, loss = np.asarray(flat), np.asarray(metrics["loss"])
        progress.set_postfix(loss=f"{float(np.mean(loss)):.3g}")
        for i, s in enumerate(seeds):
            checkpoint.save(
                out / rel[b][i],
                evaluation.unravel(jax.numpy.asarray(flat[i])),
                {
                    "name": name,
                    "network": network,
                    "policy_evaluation": dataclasses.asdict(config),
                    "controller": dataclasses.asdict(RuleBasedController()),
                    "run": {"seed": s},
                    "samples": b,
                    "final_metrics": {"loss": float(loss[i])},
                },
            )
    return ControllerValues(rel, time.perf_counter() - t0)
