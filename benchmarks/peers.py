"""Our DQN against rejax's on the same gymnax tasks, at equal settings, in one process.

    pip install -e ".[peers]"      # rejax 0.1.3 with gymnax 0.0.9: a separate environment
    python -m benchmarks.peers --out benchmarks/results [--seeds 5] [--budget 200000]

Both learners get the same environment object, network (64-64 ReLU MLP, no dueling head),
batch (128), replay (uniform, 50k), update-to-sample ratio (2 updates per 4 samples: 4
environments), hard target copy every 1000 samples, exploration schedule (1 -> 0.05 over 10%
of the budget), Adam 5e-4, double DQN, learning start, budget and seeds. rejax's learner
fixes three things ours makes options: it uses the squared error, clips gradients
elementwise (by default at infinity: none), and treats gymnax's ``done``, the time limit
included, as terminal. The matched row of ours does the same (``loss="squared"``, no clipping,
``time_limit="terminate"``); each of our defaults is then switched back alone, one row each,
so that any gap can be put down to its cause.

Both are evaluated the same way: every 10k samples, 128 greedy episodes (rejax through its own
evaluate with an argmax policy; ours in its training program). Speed: ``jit(vmap(train))``
over the seeds for both, on one device and with the same XLA flags, compilation excluded.
Writes ``DIR/peers.json``: per task and learner the samples/s and the best and final greedy
return per seed, with 95% bootstrap intervals of their means over seeds.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dcjax import stats
from experiments import gymnax_dqn
from experiments.common import machine, out_dir, positive_int, write_json

TASKS = ("CartPole-v1", "Acrobot-v1")
EVAL_EPISODES = 128
MATCHED = dataclasses.replace(
    gymnax_dqn.SETTINGS,
    eval_episodes=EVAL_EPISODES,
    max_grad_norm=float("inf"),
    loss="squared",  # 0.5 td^2: rejax's optax.l2_loss
    time_limit="terminate",
)
# One of our defaults back at a time, on top of the matched settings.
VARIANTS = {
    "ours_matched": MATCHED,
    "ours_bootstrap_time_limit": dataclasses.replace(MATCHED, time_limit="truncate"),
    "ours_huber": dataclasses.replace(MATCHED, loss="huber"),
    "ours_clip_10": dataclasses.replace(MATCHED, max_grad_norm=10.0),
}


def _timed(fn, *args):
    """(result, seconds) of a compiled call, compilation excluded."""
    compiled = jax.jit(fn).lower(*args).compile()
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, time.perf_counter() - t0


def _summary(curves: np.ndarray, samples: list[int], seeds: int, budget: int, wall: float):
    best, final = curves.max(axis=1), curves[:, -1]
    return {
        "samples_per_s": seeds * budget / wall,
        "wall_time_s": wall,
        "best_return": best.tolist(),
        "final_return": final.tolist(),
        "best_mean": stats.mean_interval(best).to_dict(),
        "final_mean": stats.mean_interval(final).to_dict(),
        "curve_samples": samples,
        "curves": curves.tolist(),
    }


def ours(task: str, settings, seeds: int, budget: int) -> dict:
    trainer, _, _ = gymnax_dqn.make_trainer(task, budget, settings)
    keys = jax.random.split(jax.random.key(0), seeds)
    hp = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (seeds,)), settings.hparams())
    (_, metrics), wall = _timed(jax.vmap(trainer.train), keys, hp)
    curves = np.asarray(metrics["eval_score"])
    samples = np.asarray(metrics["samples"][0]).tolist()
    return {**_summary(curves, samples, seeds, budget, wall), "settings": _asdict(settings)}


def rejax_dqn(task: str, settings, seeds: int, budget: int) -> dict:
    import rejax

    if tuple(settings.hidden) != (64, 64):
        raise ValueError("rejax 0.1.3's DQN network is fixed at (64, 64) hidden units")
    from rejax.evaluate import evaluate

    def greedy_eval(algo, ts, rng):
        act = lambda obs, rng: jnp.argmax(algo.agent.apply(ts.q_ts.params, obs[None])[0])
        max_steps = algo.env_params.max_steps_in_episode
        lengths, returns = evaluate(act, rng, algo.env, algo.env_params, EVAL_EPISODES, max_steps)
        return returns.mean()

    algo = (
        rejax.get_algo("dqn")
        .create(
            env=task,
            total_timesteps=budget,
            eval_freq=settings.eval_every,
            skip_initial_evaluation=True,
            num_envs=settings.num_envs,
            num_epochs=settings.num_envs // settings.train_freq,
            buffer_size=settings.buffer_size,
            fill_buffer=settings.train_start,
            batch_size=settings.batch_size,
            learning_rate=settings.lr,
            gamma=settings.discount,
            max_grad_norm=float("inf"),
            target_update_freq=settings.target_update,
            polyak=0.0,  # a hard copy
            eps_start=1.0,
            eps_end=settings.eps_end,
            exploration_fraction=settings.exploration_fraction,
            agent_kwargs={"activation": "relu"},  # its hidden layers are fixed at (64, 64)
            ddqn=True,
        )
        .replace(eval_callback=greedy_eval)
    )
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    (_, curves), wall = _timed(lambda k: jax.vmap(algo.train)(k), keys)
    curves = np.asarray(curves)
    samples = [settings.eval_every * (i + 1) for i in range(curves.shape[1])]
    return {
        **_summary(curves, samples, seeds, budget, wall),
        "settings": {"rejax": rejax.__version__ if hasattr(rejax, "__version__") else "0.1.3"},
    }


def _asdict(settings) -> dict:
    return {
        k: (str(v) if isinstance(v, float) and not np.isfinite(v) else v)
        for k, v in dataclasses.asdict(settings).items()
    }


def compare(rows: dict, a: str, b: str, key: str = "best_return") -> dict:
    """Our row ``a`` against ``b`` on one measure: the difference of means over seeds, with
    an unpaired bootstrap interval (the seeds of two learners do not pair), and its verdict
    on "a learns more"."""
    ci = stats.unpaired_difference(rows[a][key], rows[b][key])
    return {"difference": ci.to_dict(), "verdict": stats.verdict(ci)}


def run(out: Path, seeds: int, budget: int, tasks=TASKS) -> dict:
    results = {}
    for task in tasks:
        rows = {"rejax": rejax_dqn(task, MATCHED, seeds, budget)}
        for name, settings in VARIANTS.items():
            rows[name] = ours(task, settings, seeds, budget)
        results[task] = {
            "rows": rows,
            "speed_ratio_ours_matched_over_rejax": rows["ours_matched"]["samples_per_s"]
            / rows["rejax"]["samples_per_s"],
            "learning": {
                f"{name}_vs_rejax_{key}": compare(rows, name, "rejax", key)
                for name in VARIANTS
                for key in ("best_return", "final_return")
            },
        }
        print(_table(task, results[task]), flush=True)
    payload = {
        "results": results,
        "settings": {"seeds": seeds, "budget": budget, "eval_episodes": EVAL_EPISODES},
        "devices": [str(d) for d in jax.devices()],
        "machine": machine(),
    }
    write_json(out / "peers.json", payload)
    return payload


def _table(task: str, result: dict) -> str:
    lines = [f"{task}:", f"{'learner':<28}{'samples/s':>11}{'best':>22}{'final':>22}"]
    for name, r in result["rows"].items():
        b, f = r["best_mean"], r["final_mean"]
        lines.append(
            f"{name:<28}{r['samples_per_s']:>11.0f}"
            f"{b['estimate']:>8.1f} [{b['low']:.0f}, {b['high']:.0f}]".ljust(22)
            + f"{f['estimate']:>8.1f} [{f['low']:.0f}, {f['high']:.0f}]"
        )
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.peers", description=__doc__)
    parser.add_argument("--out", type=out_dir, required=True)
    parser.add_argument("--seeds", type=positive_int, default=5)
    parser.add_argument("--budget", type=positive_int, default=200_000)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    args = parser.parse_args(argv)
    run(args.out, args.seeds, args.budget, args.tasks)
    print(f"wrote {args.out / 'peers.json'}")


if __name__ == "__main__":
    main()
