from eventsae.experiments.defs import gallery
from eventsae.experiments.toy import make_toy_env, make_toy_policy


def test_a_gallery_rollout_stops_at_the_envs_horizon_under_a_larger_cap():
    """The engine's max_steps is a cap: a task whose own horizon is shorter (pick-place's 58 under a study's 60)
    ends at its horizon, where the env refuses another step."""
    env = make_toy_env("reach-right", 1, max_steps=5, speed=0.0)  # never reaches the goal
    ok, length, frames, steps = gallery._rollout(env, make_toy_policy(), None, None, 100, 0, 40, 3)
    assert not ok and length == 5 and frames.shape[0] == 3 and int(steps[-1]) == 5
