"""Constraints: sweep_without_exceeding (push cubes into a zone without crossing a line)."""

import math

from ..core import SampleError
from .base import Task
from .oracles import SweepOracle


class SweepWithoutExceeding(Task):
    name = "sweep_without_exceeding"
    ee = "spatula"
    oracle_max_steps = 8

    def reset(self, env):
        utex = self.choice(self.base_textures)
        ltex = self.choice([t for t in self.base_textures if t != utex])
        self.bound = env.add("three-sided rectangle", utex, (0.41, 0.0), -math.pi / 2, fixed=True)
        self.line_x = float(self.rng.uniform(0.41 - 0.25 * 0.27, 0.41 + 0.10 * 0.27))
        self.line = env.add("line", ltex, (self.line_x, 0.0), -math.pi / 2, fixed=True)
        self.zone = (self.line_x + 0.02 + 0.015, 0.545 + 0.015, 0.135)
        k = int(self.rng.choice([1, 2, 3], p=[0.5, 0.25, 0.25]))
        stex = self.choice(self.dragged_textures)
        dtex = self.choice([t for t in self.dragged_textures if t != stex])
        corners = [(0.57, -0.22), (0.58, 0.03)]
        if self.rng.random() < 0.5:
            corners.reverse()
        placed = []

        def cube(tex, corner, spread):
            for _ in range(100):
                x = corner[0] + float(self.rng.uniform(0, spread))
                y = corner[1] + float(self.rng.uniform(0, spread))
                if not (0.25 < x < 0.735 and -0.485 < y < 0.485):
                    continue
                if all(math.hypot(x - a, y - b) > 0.045 for a, b in placed):
                    placed.append((x, y))
                    return env.add("small block", tex, (x, y), float(self.rng.uniform(0, 2 * math.pi)))
            raise SampleError("no room for a cube")

        self.swept = [cube(stex, corners[0], 0.18) for _ in range(k)]
        env.distractors = [cube(dtex, corners[1], 0.09) for _ in range(k)]
        allowed = ["any", "one"] + (["two"] if k >= 2 else []) + (["three"] if k >= 3 else []) + ["all"]
        det = self.choice(allowed)
        self.target = {"any": 1, "one": 1, "two": 2, "three": 3, "all": k}[det]
        self.violated = False
        self.achieved = set()
        env.goals = list(self.swept)
        env.all_goals = []
        env.prompt = f"Sweep {det} {{swept_obj}} into {{bounds}} without exceeding {{constraint}}."
        env.prompt_assets = {
            "swept_obj": env.object_image("small block", stex, scaling=7.0),
            "bounds": env.object_image("three-sided rectangle", utex),
            "constraint": env.object_image("line", ltex),
        }

    def _points(self, env, bid):
        pos, yaw = env.pose(bid)
        c, s = math.cos(yaw), math.sin(yaw)
        return [(pos[0] + c * dx - s * dy, pos[1] + s * dx + c * dy)
                for dx in (-0.01, 0.01) for dy in (-0.01, 0.01)]  # z samples share the xy

    def in_zone(self, env, bid, any_point=False):
        x0, x1, hy = self.zone
        inside = [x0 < x < x1 and abs(y) < hy for x, y in self._points(env, bid)]
        return any(inside) if any_point else all(inside)

    def on_physics_step(self, env, i):
        if i % 50 == 0 and not self.violated:
            for b in self.swept:
                x, y = env.xy(b)
                if abs(x - self.line_x) > 0.02 + 0.03 or abs(y) > 0.16875 + 0.03:
                    continue  # cheap pre-test
                if any(abs(px - self.line_x) < 0.02 and abs(py) < 0.16875
                       for px, py in self._points(env, b)):
                    self.violated = True

    def update_goals(self, env, skip_oracle):
        self.on_physics_step(env, 0)
        for b in list(env.goals):
            if self.in_zone(env, b):
                env.goals.remove(b)
                self.achieved.add(b)

    def check_success(self, env, acted, n_before):
        if self.violated or any(self.in_zone(env, d, any_point=True) for d in env.distractors):
            return False, True
        if len(self.achieved) > self.target or env.out_of_workspace(env.goals):
            return False, True
        return len(self.achieved) == self.target, False

    def oracle(self, env):
        return SweepOracle(env, self)
