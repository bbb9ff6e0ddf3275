"""World resolution (``eventsae.envs.worlds``) and the record config's world: no simulator needed."""

import functools

import pytest

from eventsae.envs.libero_suites import LIBERO_SUITES

TASK0 = {s: tasks[0] for s, tasks in LIBERO_SUITES.items()}


def test_world_factory_builds_libero_envs_and_meta_world_stays_the_default():
    from eventsae.envs import make_env
    from eventsae.envs.libero import make_libero_env
    from eventsae.envs.worlds import env_identity, suite_world, task_world, world_env_factory

    f = world_env_factory("libero", image_size=32, action_dim=4)
    assert isinstance(f, functools.partial) and f.func is make_libero_env
    assert f.keywords == {"image_size": 32, "action_dim": 4}
    default = world_env_factory()
    assert isinstance(default, functools.partial) and default.func is make_env
    assert env_identity("metaworld", 64) == "metaworld:image_size=64" and env_identity("libero", 64) == "libero:image_size=64"
    assert suite_world("libero_10") == "libero" and suite_world("mt10") == "metaworld"
    assert task_world(TASK0["libero_object"]) == "libero" and task_world("push-v3") == "metaworld"
    with pytest.raises(ValueError, match="valid worlds: metaworld, libero"):
        world_env_factory("mars")


def test_record_config_checks_the_suite_against_the_world():
    from pydantic import ValidationError

    from eventsae.recording import RecordConfig

    assert RecordConfig().world == "metaworld"
    cfg = RecordConfig(world="libero", suite="libero_goal", tasks=[TASK0["libero_goal"]])
    assert cfg.tasks == ["open_the_middle_drawer_of_the_cabinet"]
    with pytest.raises(ValidationError, match="not a libero suite; the libero suites: libero_spatial"):
        RecordConfig(world="libero", suite="default")
    with pytest.raises(ValidationError, match="not a metaworld suite"):
        RecordConfig(suite="libero_10")
    with pytest.raises(ValidationError, match="not in suite"):
        RecordConfig(world="libero", suite="libero_goal", tasks=[TASK0["libero_10"]])


def test_record_defaults_to_the_policy_s_own_suite():
    """`eventsae record --policy token-vla` records the suite the built-in was trained on (phase), not the first
    study's; a policy made for another world's suite, or without one, gets the world's first; a given suite stays."""
    from types import SimpleNamespace

    from eventsae.policies.resolve import open_policy
    from eventsae.recording import RecordConfig

    token = open_policy("token-vla")
    assert token.config.suite == "phase"
    assert RecordConfig().suite is None
    assert RecordConfig().with_suite(token).suite == "phase"
    assert RecordConfig(policy="token-vla-default").with_suite(open_policy("token-vla-default")).suite == "default"
    assert RecordConfig(suite="mt10").with_suite(token).suite == "mt10"
    assert RecordConfig(world="libero").with_suite(token).suite == "libero_spatial"  # phase is no libero suite
    assert RecordConfig().with_suite(SimpleNamespace()).suite == "default"  # an adapter without a suite
    with pytest.raises(ValueError, match="not in suite 'phase', the policy's own .*--suite"):
        RecordConfig(tasks=["reach-v3"]).with_suite(token)  # the tasks are checked once the suite is known
    with pytest.raises(ValueError, match="not tasks of the metaworld world"):
        RecordConfig(tasks=["no-such-task"])  # ... and a task of no suite at once
