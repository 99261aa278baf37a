"""Environment throughput: env steps per second, JAX (vmapped, jitted scan) vs a NumPy loop.

``python -m benchmarks.env_throughput --env fisheries|crosswalk --out DIR`` writes
``DIR/env_throughput_<env>.json``: for 1, 64, 1024 and 4096 parallel environments, uniformly
random actions, auto-reset, the median of several timed runs of one jitted ``lax.scan``; beside
it, in the same run, a plain NumPy one-environment-at-a-time loop of the same model (timed
before and after the JAX rows; ratios against the faster). The
environments are split over the CPU cores, one JAX device each (``DCJAX_CPU_DEVICES=1`` for
one device); each row records its device count.

Fisheries runs the exact and the normal sampler; the crosswalk its training and evaluation
configurations (10 pedestrian slots).
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from dcjax.evaluate import action_shape
from envs_jax import crosswalk, fisheries, random_draws
from envs_jax.core import Environment
from experiments.common import machine, out_dir, positive_int, use_all_cores, write_json


def jax_throughput(env: Environment, params, num_envs: int, steps: int, repeats: int) -> dict:
    """Environments split evenly over the devices where they divide (each device runs its
    share as one vmapped scan; with ``use_cpu_cores``, one per CPU core)."""
    devices = jax.devices()
    if len(devices) < 2 or num_envs % len(devices):
        devices = devices[:1]
    local = num_envs // len(devices)
    space = env.action_space(params)
    shape = (local, *action_shape(space))
    step = jax.vmap(env.step_autoreset, in_axes=(0, 0, 0, None))

    def run_local(key, params):
        key = key[0]  # this device's key
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, local), params)

        def body(state, key_t):
            key_a, key_s = jax.random.split(key_t)
            action = random_draws.uniform_int(key_a, shape, space.n)
            obs, state, reward, *_ = step(jax.random.split(key_s, local), state, action, params)
            # The observation is part of the step: summed, so XLA cannot drop its computation.
            return state, reward.sum() + obs.sum()

        _, rewards = jax.lax.scan(body, state, jax.random.split(key, steps))
        return rewards.sum(keepdims=True)

    mesh = Mesh(np.asarray(devices), ("envs",))
    run = jax.jit(
        jax.shard_map(
            run_local, mesh=mesh, in_specs=(P("envs"), P()), out_specs=P("envs"), check_vma=False
        )
    )
    keys = lambda i: jax.device_put(
        jax.random.split(jax.random.key(i), len(devices)), NamedSharding(mesh, P("envs"))
    )

    t0 = time.perf_counter()
    run(keys(0), params).block_until_ready()
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        k = keys(i + 1)
        t0 = time.perf_counter()
        run(k, params).block_until_ready()
        times.append(time.perf_counter() - t0)
    median = float(np.median(times))
    return {
        "num_envs": num_envs,
        "devices": len(devices),
        "steps_per_env": steps,
        "median_s": median,
        "steps_per_s": num_envs * steps / median,
        "compile_s": compile_s,
        "repeats": repeats,
    }


# --------------------------------------------------------------------------------------------
# Plain NumPy loops, one environment at a time


def numpy_fisheries(params: fisheries.FisheriesParams, total_steps: int) -> dict:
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


def numpy_crosswalk(p: crosswalk.CrosswalkParams, total_steps: int) -> dict:
    """The crosswalk model written directly with NumPy arrays over the pedestrian slots."""
    rng = np.random.default_rng(0)
    n, dt, substeps = p.max_peds, p.sim_dt, p.substeps
    accels = np.asarray(p.accelerations)
    ox0, ox1, oy0, oy1 = p.obstacle

    def reset():
        state = {
            "x": p.ego_start_x,
            "v": rng.uniform(*p.ego_start_v),
            "px": rng.uniform(*p.ped_x, size=n),
            "py": rng.integers(p.ped_y[0], p.ped_y[1] + 1, size=n).astype(float),
            "pv": rng.uniform(0.0, p.ped_start_v_max, size=n),
            "t": 0,
        }
        state["on"] = (rng.random(n) < p.p_birth) & (rng.random() >= p.no_ped_prob)
        return state

    def observe(s):
        fx = s["x"] + p.ego_length / 2
        dx, dy = s["px"] - fx, s["py"]
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.sort(np.stack([(ox0 - fx) / dx, (ox1 - fx) / dx]), axis=0)
            ty = np.sort(np.stack([oy0 / dy, oy1 / dy]), axis=0)
        t_in = np.maximum.reduce([np.zeros(n), tx[0], ty[0]])
        t_out = np.minimum.reduce([np.ones(n), tx[1], ty[1]])
        seen = s["on"] & ~(t_in <= t_out)
        y = np.where(seen, s["py"] + p.pos_noise * rng.standard_normal(n), crosswalk.ABSENT_Y)
        v = np.where(seen, s["pv"] + p.vel_noise * rng.standard_normal(n), crosswalk.ABSENT_V)
        return np.concatenate([[s["x"] / 37, s["v"] / 8], np.stack([y / 5, v / 2], 1).ravel()])

    s = reset()
    observe(s)
    t0 = time.perf_counter()
    for _ in range(total_steps):
        a = accels[rng.integers(len(accels))]
        done = False
        for _sub in range(substeps):
            s["x"] = max(s["x"], s["x"] + s["v"] * dt + 0.5 * a * dt * dt)
            s["v"] = min(max(s["v"] + a * dt, 0.0), p.ego_max_v)
            s["py"] = np.minimum(s["py"] + s["pv"] * dt, p.ped_exit_y)
            s["pv"] = p.ped_desired_v + p.ped_speed_noise * rng.integers(-1, 2, size=n)
            s["on"] &= s["py"] < p.ped_exit_y
            hit = np.any(s["on"] & (np.abs(s["x"] - s["px"]) < 2.5) & (np.abs(s["py"]) < 1.4))
            if hit or s["x"] >= p.goal_x:
                done = True
                break
        s["t"] += 1
        if done or s["t"] >= p.max_steps:
            s = reset()
        observe(s)
    elapsed = time.perf_counter() - t0
    return {"steps": total_steps, "seconds": elapsed, "steps_per_s": total_steps / elapsed}


# --------------------------------------------------------------------------------------------

ENVS = {
    "fisheries": {
        "env": fisheries.Fisheries,
        "description": "fisheries (10 boats, paper parameters), random policy, auto-reset",
        "variants": {
            "exact": fisheries.multi_boat(),
            "normal": fisheries.multi_boat(sampler="normal"),
        },
        "numpy": lambda steps: numpy_fisheries(fisheries.multi_boat(), steps),
    },
    "crosswalk": {
        "env": crosswalk.Crosswalk,
        "description": "occluded crosswalk (10 pedestrian slots), random policy, auto-reset",
        "variants": {"train": crosswalk.train(), "eval": crosswalk.evaluation()},
        "numpy": lambda steps: numpy_crosswalk(crosswalk.train(), steps),
    },
}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.env_throughput", description=__doc__
    )
    parser.add_argument("--env", choices=sorted(ENVS), default="fisheries")
    parser.add_argument("--out", type=out_dir, required=True)
    parser.add_argument("--envs", type=positive_int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument(
        "--variants", nargs="+", help="fisheries: exact normal; crosswalk: train eval (default all)"
    )
    parser.add_argument("--repeats", type=positive_int, default=5)
    parser.add_argument("--numpy-steps", type=positive_int, default=20000)
    args = parser.parse_args(argv)
    spec = ENVS[args.env]
    variants = args.variants or list(spec["variants"])
    unknown = sorted(set(variants) - set(spec["variants"]))
    if unknown:
        parser.error(f"unknown variants {unknown} for {args.env}: one of {list(spec['variants'])}")

    # The NumPy loop runs before and after the JAX rows; the ratios use the faster of its two
    # measurements (the 2-core machine's speed drifts: one run measured the loop at 35k steps/s
    # and others at 52-57k), so they err low rather than high.
    numpy_rows = [spec["numpy"](args.numpy_steps)]
    print(f"numpy loop: {numpy_rows[0]['steps_per_s']:,.0f} steps/s")
    env = spec["env"]()
    rows = []
    for variant in variants:
        params = spec["variants"][variant]
        for num_envs in args.envs:
            # Keep each timed run around 0.3-1 s of work.
            steps = int(np.clip(400_000 // num_envs, 20, 2000))
            row = jax_throughput(env, params, num_envs, steps, args.repeats)
            row["variant"] = variant
            rows.append(row)
            print(f"{variant:>6}, {num_envs:>5} envs: {row['steps_per_s']:>12,.0f} steps/s")
    numpy_rows.append(spec["numpy"](args.numpy_steps))
    print(f"numpy loop again: {numpy_rows[1]['steps_per_s']:,.0f} steps/s")
    numpy_row = max(numpy_rows, key=lambda r: r["steps_per_s"])
    for row in rows:
        row["speedup_vs_numpy"] = row["steps_per_s"] / numpy_row["steps_per_s"]
        print(
            f"{row['variant']:>6}, {row['num_envs']:>5} envs: "
            f"{row['speedup_vs_numpy']:.1f}x the faster numpy loop"
        )
    out = args.out / f"env_throughput_{args.env}.json"
    write_json(
        out,
        {
            "env": spec["description"],
            "jax": rows,
            "numpy_loop": numpy_row,
            "numpy_loop_runs": numpy_rows,
            "machine": machine(),
        },
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    use_all_cores()
    main()
