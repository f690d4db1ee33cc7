"""Lockstep evaluation on roads with obstacles against the per-episode runner: the state
controllers bit for bit, the image barrier policy and its oracle probe collision for collision."""

from __future__ import annotations

from attclf.evaluation import SuiteConfig, parse_controllers

from .conftest import both, records, strip


def _near(**kw) -> SuiteConfig:
    """An obstacle suite with obstacles close ahead: lane keeping alone hits some within the episode."""
    import dataclasses

    from attclf.sim.obstacles import ObstacleConfig

    near = ObstacleConfig(first_s=(25.0, 30.0), spacing=(20.0, 25.0), intrusion=(1.3, 1.6))

    class Near(SuiteConfig):
        obstacles = property(lambda self: near)

        def env_config(self, render):
            return dataclasses.replace(super().env_config(render), obstacles=near)

    return Near(scenario="obstacles", **kw)


def test_state_controllers_on_roads_with_obstacles_give_the_per_episode_results_exactly(checkpoints):
    specs = parse_controllers(["clf", "cbf-clf", "att-clf-state", "att-clf-cbf-state"],
                              [f"att-clf-state={checkpoints['att_clf_state']}",
                               f"att-clf-cbf-state={checkpoints['att_clf_cbf_state']}"])
    ref, lock = both(specs, _near(episodes=3, steps=40), record=3, batch=2)
    assert strip(lock) == strip(ref)
    # the barrier state policy read the obstacle truths: it hit fewer than lane keeping alone
    assert records(lock, "att-clf-cbf-state")["collisions_per_episode"] < records(lock, "clf")["collisions_per_episode"]
    for name in ("clf", "att-clf-state"):  # collisions ended episodes of the batched controllers
        steps = [e["steps"] for e in records(lock, name)["episodes"]]
        assert records(lock, name)["collisions_per_episode"] > 0 and min(steps) < 40, name


def test_the_image_barrier_policy_and_its_oracle_probe_on_roads_with_obstacles(small):
    """Untrained, the image barrier policy sees no obstacle (every presence logit 0) and keeps
    its lane into them; its +oracle probe gets the true obstacle slots (the gate's
    oracle-obstacles access) and its barrier rows keep it clear more often; both runners agree."""
    path = small["att_clf_cbf_image"]
    specs = parse_controllers(["att-clf-cbf-image", "att-clf-cbf-image+oracle"], [f"att-clf-cbf-image={path}"])
    assert specs[1]().reads == "oracle-obstacles" and specs[0]().reads == "image"
    ref, lock = both(specs, _near(episodes=3, steps=40), batch=3)
    for res in (ref, lock):
        plain, oracle = (records(res, n)["collisions_per_episode"] for n in ("att-clf-cbf-image", "att-clf-cbf-image+oracle"))
        assert oracle < plain
    for name in ("att-clf-cbf-image", "att-clf-cbf-image+oracle"):
        assert [e["collisions"] for e in records(lock, name)["episodes"]] == \
            [e["collisions"] for e in records(ref, name)["episodes"]]
