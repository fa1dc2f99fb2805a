"""UavVlnEnv: every event from scripted commands, rewards, observations, env checker."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.env import ENV_ID, UavVlnEnv
from recoverfly.sim.testing import fixture_episode, fixture_object, fixture_scene

CFG = RecoverflyConfig().with_overrides({"sim.image_size": 64})


def act(dx=0.0, dz=0.0, dpsi=0.0, land=0, invalid=0):
    return {"command": np.array([dx, dz, dpsi], np.float32), "land": land, "invalid": invalid}


@pytest.fixture(scope="module")
def env():
    e = UavVlnEnv(CFG, fixture_scene, fixture_object)
    yield e
    e.close()


def run(env, episode, actions):
    obs, info = env.reset(options={"episode": episode})
    out = []
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        out.append((r, te, tr, info))
        if te or tr:
            break
    return out


def test_land_inside_is_success(env):
    (r, te, tr, info), = run(env, fixture_episode(target=(10.0, 0.0, 0.0)), [act(5, 0, 0, land=1)])
    assert info["event"] == "success" and te and not tr and info["success"]
    assert r == pytest.approx(3.0)  # LAND ignores the command: no movement, no progress
    assert info["position"] == (0.0, 0.0, 10.0) and info["path_length"] == 0.0


def test_land_outside_is_early_stop(env):
    (r, te, _, info), = run(env, fixture_episode(), [act(land=1)])
    assert info["event"] == "early_stop" and te and not info["success"] and r == pytest.approx(-0.8)


def test_hovering_inside_is_success_after_still_steps(env):
    out = run(env, fixture_episode(target=(10.0, 0.0, 0.0)), [act(0.1, 0, 0.3)] * 12)
    assert len(out) == 10 and out[-1][3]["event"] == "success" and out[-1][1]
    assert all(o[3]["event"] is None for o in out[:-1])


def test_invalid_actions_are_no_ops_that_end_stuck(env):
    out = run(env, fixture_episode(), [act(5, 5, 1.0, land=1, invalid=1)] * 12)
    assert len(out) == 10
    assert all(o[3]["position"] == (0.0, 0.0, 10.0) and o[3]["invalid"] for o in out)
    assert [round(o[0], 6) for o in out] == [-0.5] * 9 + [-1.7]
    assert out[-1][3]["event"] == "stuck"


def test_turning_away_ends_away(env):
    # turn around, then fly away from the target at +x: distance grows every step
    out = run(env, fixture_episode(), [act(2, 0, math.pi)] + [act(2, 0, 0)] * 12)
    assert len(out) == 10 and out[-1][3]["event"] == "away" and out[-1][1]
    d = [fixture_episode().reference_length] + [o[3]["distance"] for o in out]
    assert [o[0] for o in out[:-1]] == pytest.approx([0.02 * (d[k] - d[k + 1]) for k in range(9)])
    assert -0.04 < out[0][0] < -0.035  # 2 m further away (3-D distance)
    assert out[-1][0] == pytest.approx(0.02 * (d[9] - d[10]) - 1.5)


def test_flying_into_the_wall_is_a_collision_and_blocks_the_move(env):
    ep = fixture_episode(scene="fixture-wall", start=(2.5, 0.0, 10.0, 0.0), target=(40.0, 0.0, 0.0))
    out = run(env, ep, [act(5), act(5)])
    assert out[0][3]["event"] is None and out[0][3]["position"] == pytest.approx((7.5, 0.0, 10.0))
    r, te, _, info = out[1]
    assert info["event"] == "collision" and te and r == pytest.approx(-2.0)
    assert info["position"] == pytest.approx((7.5, 0.0, 10.0)) and info["path_length"] == pytest.approx(5.0)


def test_depth_check_catches_what_the_sweep_allows(env):
    # ends 0.7 m from the wall face: the 0.5 m sphere is clear, front depth is not
    ep = fixture_episode(scene="fixture-wall", start=(4.2, 0.0, 10.0, 0.0), target=(40.0, 0.0, 0.0))
    assert not env.reset(options={"episode": ep})[0]["front_depth"].min() < 1.0
    (r, te, _, info), = run(env, ep, [act(5.0)])
    assert info["event"] == "collision" and te and info["position"] == pytest.approx((9.2, 0.0, 10.0))


def test_ground_collision(env):
    out = run(env, fixture_episode(), [act(0, -5, 0)] * 3)
    assert [o[3]["event"] for o in out] == [None, "collision"]  # 10 -> 5 ok, 5 -> 0 hits the ground


def test_timeout_and_truncation():
    for trunc in (False, True):
        cfg = CFG.with_overrides({"events.max_steps": 4, "events.timeout_is_truncation": trunc})
        e = UavVlnEnv(cfg, fixture_scene, fixture_object)
        out = run(e, fixture_episode(target=(150.0, 0.0, 0.0)), [act(1.0)] * 6)
        e.close()
        r, te, tr, info = out[-1]
        assert len(out) == 4 and info["event"] == "timeout" and (te, tr) == (not trunc, trunc)
        progress = 0.02 * (out[-2][3]["distance"] - info["distance"])
        assert 0.015 < progress < 0.02 and r == pytest.approx(progress - 1.0)
        with pytest.raises(RuntimeError):
            e.step(act())


def test_observation_and_info_contents(env):
    obs, info = env.reset(options={"episode": fixture_episode(distractors=((0.0, 30.0, 0.0),))})
    assert env.observation_space.contains(obs)
    assert obs["prompt"] == "Fly straight ahead and find the target. The target is a small red car."
    assert obs["pose"].tolist() == [0.0, 0.0, 10.0, 0.0]
    assert info["distance"] == pytest.approx(math.sqrt(50**2 + 10**2)) and info["step"] == 0
    obs, _, _, _, info = env.step(act(5, 0, math.pi / 2))  # now heading +y: target to the right
    assert obs["prompt"].startswith("Fly to your right and")
    assert info["position"] == pytest.approx((0.0, 5.0, 10.0), abs=1e-5)
    assert len(env.world.target_bodies) == 1


def test_same_episode_same_observations(env):
    ep = fixture_episode(scene="fixture-wall", start=(-5.0, 3.0, 8.0, 0.4))
    a, _ = env.reset(options={"episode": ep})
    a1 = env.step(act(3, 1, 0.2))[0]
    env.reset(options={"episode": fixture_episode()})  # another scene in between
    b, _ = env.reset(options={"episode": ep})
    b1 = env.step(act(3, 1, 0.2))[0]
    for k in ("front_rgb", "down_rgb", "front_depth", "pose"):
        np.testing.assert_array_equal(a[k], b[k])
        np.testing.assert_array_equal(a1[k], b1[k])


def test_reset_without_episode_is_a_clear_error():
    e = UavVlnEnv(CFG, fixture_scene, fixture_object)
    with pytest.raises(ValueError, match="episode"):
        e.reset()
    e.close()


def test_env_checker_and_registration():
    e = UavVlnEnv(CFG, fixture_scene, fixture_object, default_episode=fixture_episode())
    check_env(e, skip_render_check=True)
    e.close()
    made = gym.make(ENV_ID, cfg=CFG, scene_lookup=fixture_scene, object_builder=fixture_object,
                    default_episode=fixture_episode())
    obs, _ = made.reset(seed=0)
    assert obs["front_rgb"].shape == (64, 64, 3)
    made.close()
