"""A rule-based controller of the crosswalk's car: a baseline, a reference for the learned
policies, and the policy whose value the controller corrections start from."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.crosswalk import ABSENT_Y, CrosswalkParams


@struct.dataclass
class RuleBasedController:
    """Brake for visible pedestrians near the lane, slow down behind the obstacle, else go.

    Reads only the latest observation (the last row of a k-Markov history is fine too):

    * *conflict*: some visible pedestrian is observed in the band ``y in (y_low, y_high)``,
      i.e. in the lane or about to enter it. While the car has not reached the conflict zone
      (``x < zone_x``, where its box could touch a pedestrian of the crosswalk), it brakes
      hard if holding its speed one more decision step would leave it unable to stop
      ``margin`` before the zone, and holds its speed otherwise;
      inside the zone it accelerates to clear it.
    * *caution*: approaching the obstacle's shadow (``x < zone_x``) faster than
      ``cautious_v``, it brakes gently, to have time to react to pedestrians that step out of it.
    * otherwise it accelerates.

    Returns an action index of ``accelerations`` = (-4, -2, 0, 2).
    """

    # Defaults chosen among a handful of settings by their evaluation-configuration collision
    # rate and time to cross (4000 episodes each); see experiments/crosswalk.py baselines.
    y_low: float = -4.5
    y_high: float = 2.5
    zone_x: float = 20.5  # 23 - 2.5: below it the car cannot touch a pedestrian
    cautious_v: float = 3.0
    margin: float = 1.0

    def __call__(self, obs: jax.Array, params: CrosswalkParams) -> jax.Array:
        obs = obs[-1] if obs.ndim == 2 else obs
        sx, sv, sy, _ = params.obs_scale
        x, v = obs[0] * sx, obs[1] * sv
        y = obs[2::2] * sy
        seen = y > ABSENT_Y + 0.5  # hidden / absent slots read exactly ABSENT_Y
        conflict = jnp.any(seen & (y > self.y_low) & (y < self.y_high))
        before_zone = x < self.zone_x
        # Where the car would stop if it held its speed one more decision step, then braked.
        stopping_x = x + v * params.decision_period + v * v / (2 * 4.0)
        index = {a: i for i, a in enumerate(params.accelerations)}
        brake, gentle, hold, go = (index[a] for a in (-4.0, -2.0, 0.0, 2.0))
        must_stop = stopping_x >= self.zone_x - self.margin
        action = jnp.where(
            conflict,
            jnp.where(before_zone, jnp.where(must_stop, brake, hold), go),
            jnp.where(before_zone & (v > self.cautious_v), gentle, go),
        )
        return action.astype(jnp.int32)
