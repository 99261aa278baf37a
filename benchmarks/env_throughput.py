"""Environment throughput: env steps per second, JAX (vmapped, jitted scan) vs a NumPy loop.

``python -m benchmarks.env_throughput --env fisheries --out DIR`` writes
``DIR/env_throughput.json``: for 1, 64, 1024 and 4096 parallel environments, random policy,
auto-reset, the median of several timed runs of one jitted ``lax.scan``; beside it, in the same
run, a plain NumPy one-environment-at-a-time loop of the same model.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import jax
import numpy as np

from envs_jax.fisheries import Fisheries, multi_boat
from experiments.common import machine, positive_int, write_json


def jax_throughput(params, num_envs: int, steps: int, repeats: int) -> dict:
    env = Fisheries()
    n = params.n_boats
    n_actions = len(params.actions)

    @jax.jit
    def run(key):
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), params)

        def body(state, key_t):
            key_a, key_s = jax.random.split(key_t)
            action = jax.random.randint(key_a, (num_envs, n), 0, n_actions)
            step = jax.vmap(env.step_autoreset, in_axes=(0, 0, 0, None))
            _, state, reward, *_ = step(jax.random.split(key_s, num_envs), state, action, params)
            return state, reward.sum()

        _, rewards = jax.lax.scan(body, state, jax.random.split(key, steps))
        return rewards.sum()

    t0 = time.perf_counter()
    run(jax.random.key(0)).block_until_ready()
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        run(jax.random.key(i + 1)).block_until_ready()
        times.append(time.perf_counter() - t0)
    median = float(np.median(times))
    return {
        "num_envs": num_envs,
        "steps_per_env": steps,
        "median_s": median,
        "steps_per_s": num_envs * steps / median,
        "compile_s": compile_s,
        "repeats": repeats,
    }


def numpy_throughput(params, total_steps: int) -> dict:
    """The same model, one environment at a time, in plain NumPy."""
    rng = np.random.default_rng(0)
    n = params.n_boats
    shares = np.asarray(params.actions)
    f_max, scale = float(params.max_population), params.n_boats / float(params.max_population)
    uniform = np.full(n, 1.0 / n)

    def reset():
        return rng.multinomial(int(params.initial_population), uniform), 0

    fish, season = reset()
    t0 = time.perf_counter()
    for _ in range(total_steps):
        a = shares[rng.integers(0, len(shares), size=n)]
        catch = np.minimum(rng.poisson(params.efficiency * a * fish), fish)
        _reward = scale * (catch - params.fishing_cost * a**2)
        remainder = int(np.sum(fish - catch))
        season += 1
        if remainder < params.min_population or season >= params.horizon:
            fish, season = reset()
            continue
        grown = math.floor(remainder * math.exp(params.growth_rate * (1 - remainder / f_max)))
        fish = rng.multinomial(grown, uniform)
    elapsed = time.perf_counter() - t0
    return {"steps": total_steps, "seconds": elapsed, "steps_per_s": total_steps / elapsed}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.env_throughput", description=__doc__
    )
    parser.add_argument("--env", choices=["fisheries"], default="fisheries")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--envs", type=positive_int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument(
        "--samplers", nargs="+", choices=["exact", "normal"], default=["exact", "normal"]
    )
    parser.add_argument("--repeats", type=positive_int, default=5)
    parser.add_argument("--numpy-steps", type=positive_int, default=20000)
    args = parser.parse_args(argv)

    numpy_row = numpy_throughput(multi_boat(), args.numpy_steps)
    print(f"numpy loop: {numpy_row['steps_per_s']:,.0f} steps/s")
    rows = []
    for sampler in args.samplers:
        params = multi_boat(sampler=sampler)
        for num_envs in args.envs:
            # Keep each timed run around 0.3-1 s of work.
            steps = int(np.clip(200_000 // num_envs, 20, 2000))
            row = jax_throughput(params, num_envs, steps, args.repeats)
            row["sampler"] = sampler
            row["speedup_vs_numpy"] = row["steps_per_s"] / numpy_row["steps_per_s"]
            rows.append(row)
            print(
                f"{sampler:>6} sampler, {num_envs:>5} envs: {row['steps_per_s']:>12,.0f} steps/s "
                f"({row['speedup_vs_numpy']:.1f}x numpy)"
            )
    write_json(
        args.out / "env_throughput.json",
        {
            "env": "fisheries (10 boats, paper parameters), random policy, auto-reset",
            "jax": rows,
            "numpy_loop": numpy_row,
            "machine": machine(),
        },
    )
    print(f"wrote {args.out / 'env_throughput.json'}")


if __name__ == "__main__":
    main()
