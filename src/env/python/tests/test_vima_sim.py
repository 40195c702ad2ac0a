"""Tests of the built-in simulator's pieces that are simplest to check in Python: pose sampling,
success checks and the oracle's pick rules. Plain unittest (pytest collects it too), run by
`cargo test` through the project's venv: `python -m unittest discover -s src/env/python/tests`
with `src/env/python` on the path.
"""

import math
import unittest

import numpy as np

import vima_sim
from vima_sim.core import BOUNDS_HIGH, BOUNDS_LOW, wrap_angle

SEEDS = range(3)


def episodes(task):
    """(env, seed) for a few seeds of `task`, blind (no camera renders), closed afterwards."""
    env = vima_sim.make(task, seed=0)
    env.render_images = False
    try:
        for s in SEEDS:
            env.seed(s)
            env.reset()
            yield env, s
    finally:
        env.close()


class PoseSampling(unittest.TestCase):
    def test_objects_start_inside_the_workspace(self):
        for task in vima_sim.ALL_TASKS:
            for env, s in episodes(task):
                for bid in env.objects:
                    x, y = env.xy(bid)
                    self.assertTrue(BOUNDS_LOW[0] <= x <= BOUNDS_HIGH[0], (task, s, bid, x))
                    self.assertTrue(BOUNDS_LOW[1] <= y <= BOUNDS_HIGH[1], (task, s, bid, y))

    def test_a_sampled_pose_keeps_off_occupied_boxes_and_away_from_kept_points(self):
        for env, s in episodes("visual_manipulation"):
            occupied = [env.aabb_xy(b) for b in env.objects]
            keep = [(0.5, 0.0, 0.15)]
            for _ in range(20):
                (x, y), _ = env.sample_pose((0.05, 0.05, 0.05), occupied=occupied, keep_away=keep)
                for cx, cy, hx, hy in occupied:
                    self.assertFalse(abs(x - cx) < hx and abs(y - cy) < hy, (s, x, y))
                self.assertGreaterEqual(math.hypot(x - 0.5, y), 0.15, (s, x, y))

    def test_the_same_seed_gives_the_same_scene(self):
        def scene():
            env = vima_sim.make("rearrange", seed=0)
            env.render_images = False
            env.seed(7)
            env.reset()
            poses = sorted((b, tuple(np.round(env.xy(b), 9))) for b in env.objects)
            env.close()
            return poses

        self.assertEqual(scene(), scene())


class SuccessChecks(unittest.TestCase):
    def test_a_goal_is_met_at_its_target_and_not_away_from_it(self):
        for env, s in episodes("visual_manipulation"):
            g = env.task.oracle_goals(env)[0]
            self.assertFalse(env.goal_met(g), s)
            env.teleport(g.obj, g.pos[:2], env.pose(g.obj)[1])
            self.assertTrue(env.goal_met(g), s)
            env.teleport(g.obj, (g.pos[0] + g.eps * 1.5, g.pos[1]), env.pose(g.obj)[1])
            self.assertFalse(env.goal_met(g), s)

    def test_the_oracle_solves_each_task(self):
        for task in vima_sim.ALL_TASKS:
            for env, s in episodes(task):
                oracle, done, info = env.task.oracle(env), False, {}
                obs = None
                for _ in range(env.oracle_max_steps + 2):
                    obs, _, done, info = env.step(oracle.act(obs), skip_oracle=False)
                    if done:
                        break
                self.assertTrue(info.get("success"), (task, s, info))


class PickRules(unittest.TestCase):
    def test_deterministic_picks_land_on_their_object(self):
        for task in ("visual_manipulation", "rotate", "same_shape", "twist"):
            for env, s in episodes(task):
                oracle = env.task.oracle(env)
                g = env.task.oracle_goals(env)[0].obj
                for rule in ("central", "canonical", "axis", "pick"):
                    point = getattr(oracle, rule + "_point")(g)
                    hit, _ = env.first_hit(point)
                    self.assertEqual(hit, g, (task, s, rule))

    def test_the_central_point_does_not_move_with_the_random_stream(self):
        for env, s in episodes("rotate"):
            oracle = env.task.oracle(env)
            g = env.task.oracle_goals(env)[0].obj
            first = oracle.central_point(g)
            oracle.pick_point(g)  # draws from the env's stream
            self.assertTrue(np.allclose(first, oracle.central_point(g)), s)

    def test_angles_wrap_into_one_turn(self):
        for a in (-7.0, -math.pi, 0.0, 3.0, math.pi, 10.0):
            w = wrap_angle(a)
            self.assertTrue(-math.pi <= w < math.pi, (a, w))
            self.assertAlmostEqual(math.cos(w), math.cos(a), places=12)


if __name__ == "__main__":
    unittest.main()
