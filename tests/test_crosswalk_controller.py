"""The rule-based controller's decisions on hand-made observations."""

import jax.numpy as jnp
import pytest
from test_crosswalk import ENV, QUIET, make_state

from envs_jax import crosswalk as cw
from envs_jax.crosswalk_controller import RuleBasedController


@pytest.mark.parametrize(
    "ego_x, ego_v, ped_y, expected",
    [
        (14.0, 6.0, 0.0, 0),  # conflict, could not stop before x = 19.5 after one more step: brake
        (5.0, 2.0, 0.0, 2),  # conflict, stops in time: hold the speed
        (22.0, 3.0, 0.0, 3),  # conflict, already in the zone: clear it
        (10.0, 6.0, 3.0, 1),  # pedestrian has cleared the lane; fast behind the obstacle: gentle
        (10.0, 2.0, None, 3),  # nobody seen, slow: go
        (25.0, 6.0, None, 3),
    ],
)
def test_rule_based_controller(ego_x, ego_v, ped_y, expected):
    params = cw.train(max_peds=2, **QUIET)
    peds = [(25.0, ped_y, 1.0) if ped_y is not None else None, None]
    obs = ENV.observe(jnp.full((4,), 0.5), make_state(ego_x, ego_v, peds), params)
    controller = RuleBasedController()
    assert int(controller(obs, params)) == expected
    assert int(controller(jnp.stack([obs, obs]), params)) == expected  # k-Markov input
