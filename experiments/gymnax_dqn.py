"""Our DQN learner on any gymnax environment (``pip install -e ".[gymnax]"``).

``python -m experiments.gymnax_dqn --env CartPole-v1 --seeds 5 --budget 200000 --out DIR``
trains one run per seed (all in one vmapped program), evaluates the greedy policy every
``--eval-every`` samples, keeps each run's best snapshot and writes ``DIR/gymnax_<env>.json``:
per seed the best and final greedy returns and where the best was reached.

The settings (:data:`SETTINGS`) are chosen for these classic-control tasks and stay theirs:
the crosswalk and the fisheries keep the paper's. They were picked on CartPole-v1 with seeds
0-4 at 200k samples, the first of six variants whose best greedy return reached 400 for
every seed (the others: 1-4 of 5; docs/peers.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

from dcjax import dqn, sweep
from dcjax.networks import mlp_qmodel
from envs_jax.gymnax_env import gymnax_env
from experiments.common import command, machine, out_dir, positive_int, use_all_cores, write_json


@dataclasses.dataclass(frozen=True)
class GymnaxSettings:
    """A plain double DQN (no dueling head, uniform replay) for small gymnax tasks."""

    hidden: tuple[int, ...] = (64, 64)
    num_envs: int = 4
    buffer_size: int = 50_000
    batch_size: int = 128
    train_freq: int = 2  # one update per 2 samples
    train_start: int = 1_000
    target_update: int = 1_000  # samples between hard target copies
    discount: float = 0.99
    lr: float = 5e-4
    exploration_fraction: float = 0.1
    eps_end: float = 0.05
    max_grad_norm: float = 10.0
    huber_delta: float = 1.0
    loss: str = "huber"
    prioritized: bool = False
    dueling: bool = False
    eval_every: int = 10_000
    eval_episodes: int = 20
    time_limit: str = "truncate"  # "terminate": no bootstrap through the time limit

    def config(self, total_samples: int, max_steps: int, **overrides) -> dqn.DQNConfig:
        base = dict(
            total_samples=total_samples,
            num_envs=self.num_envs,
            buffer_size=self.buffer_size,
            batch_size=self.batch_size,
            train_freq=self.train_freq,
            train_start=self.train_start,
            target_update=self.target_update,
            discount=self.discount,
            prioritized=self.prioritized,
            max_grad_norm=self.max_grad_norm,
            huber_delta=self.huber_delta,
            loss=self.loss,
            eval_every=self.eval_every,
            eval_episodes=self.eval_episodes,
            eval_max_steps=max_steps,
            keep_best=True,
        )
        return dqn.DQNConfig(**{**base, **overrides})

    def hparams(self) -> dqn.HParams:
        return dqn.HParams(
            lr=self.lr, exploration_fraction=self.exploration_fraction, eps_end=self.eps_end
        )


SETTINGS = GymnaxSettings()


def make_trainer(env_name: str, total_samples: int, settings: GymnaxSettings = SETTINGS, **kw):
    """The DQN program of ``env_name`` (a gymnax id) and its environment."""
    env, params = gymnax_env(env_name, time_limit=settings.time_limit)
    obs, _ = env.reset(jax.random.key(0), params)
    n_actions = env.action_space(params).n
    qmodel = mlp_qmodel(obs, n_actions, settings.hidden, dueling=settings.dueling)
    max_steps = int(params.max_steps_in_episode)
    config = settings.config(total_samples, max_steps, **kw)
    return dqn.make_train(config, env, qmodel, params), env, params


def train(
    env_name: str,
    seeds: int,
    budget: int,
    settings: GymnaxSettings = SETTINGS,
    progress: bool = True,
    **config_overrides,
) -> dict:
    """Train ``seeds`` runs; per seed the best and final greedy evaluation returns."""
    trainer, _, _ = make_trainer(env_name, budget, settings, **config_overrides)
    run_seeds, hp, _ = sweep.grid(settings.hparams(), seeds)
    t0 = time.perf_counter()
    result = sweep.run(
        trainer, sweep.run_keys(run_seeds), hp, mode="vmap", progress=progress, desc=env_name
    )
    wall = time.perf_counter() - t0
    scores = np.asarray(result.metrics["eval_score"])  # (runs, chunks)
    samples = np.asarray(result.metrics["samples"][0])
    best_at = scores.argmax(axis=1)
    return {
        "env": env_name,
        "seeds": run_seeds,
        "budget": budget,
        "best_return": scores.max(axis=1).tolist(),
        "final_return": scores[:, -1].tolist(),
        "best_at_samples": samples[best_at].tolist(),
        "curve_samples": samples.tolist(),
        "curves": scores.tolist(),
        "wall_time_s": wall,
        "samples_per_s": seeds * budget / wall,
        "settings": {
            **dataclasses.asdict(settings),
            **config_overrides,
        },
    }


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.gymnax_dqn", description=__doc__)
    parser.add_argument("--env", default="CartPole-v1", help="a gymnax environment id")
    parser.add_argument("--seeds", type=positive_int, default=5)
    parser.add_argument("--budget", type=positive_int, default=200_000, help="samples per run")
    parser.add_argument("--out", type=out_dir, required=True)
    args = parser.parse_args(argv)
    try:
        payload = train(args.env, args.seeds, args.budget)
    except ValueError as err:  # a budget that is not a multiple of the evaluation period
        parser.error(str(err))
    payload["machine"] = machine()
    path = args.out / f"gymnax_{args.env}.json"
    write_json(path, payload)
    for s, b, f in zip(
        payload["seeds"], payload["best_return"], payload["final_return"], strict=True
    ):
        print(f"seed {s}: best greedy return {b:.1f}, final {f:.1f}")
    print(f"{payload['samples_per_s']:.0f} samples/s; wrote {path}")


if __name__ == "__main__":
    use_all_cores()
    main()
