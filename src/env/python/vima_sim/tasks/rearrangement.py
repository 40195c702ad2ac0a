"""Rearrangement: rearrange and rearrange_then_restore (reach a goal scene, then undo it)."""

import math

from .. import assets as A
from ..core import Goal
from .base import Task


class Rearrange(Task):
    name = "rearrange"
    oracle_max_steps = 5
    restore = False

    def reset(self, env):
        n = int(self.rng.choice([1, 2, 3], p=[0.4, 0.4, 0.2]))
        conflict = self.rng.random() < 0.5
        shapes = [self.choice(self.dragged_shapes) for _ in range(n)]
        texs = [self.choice(self.dragged_textures) for _ in range(n)]
        dragged = [env.spawn(s, t) for s, t in zip(shapes, texs)]
        targets = {b: (env.xy(b), env.pose(b)[1]) for b in dragged}
        scene = env.scene_image([env.item(b) for b in dragged])
        for b in reversed(dragged):
            o = env.objects[b]
            ka = [(x, y, max((o.size[0] + env.objects[t].size[0]) / 2,
                             (o.size[1] + env.objects[t].size[1]) / 2) + 0.01)
                  for t, ((x, y), _) in targets.items()]
            occ = [env.aabb_xy(x) for x in env.objects if x != b]
            xy, yaw = env.sample_pose(o.size, occupied=occ, keep_away=ka)
            env.teleport(b, xy, yaw)
        starts = {b: env.xy(b) for b in dragged}
        goals = []
        env.distractors = []
        if n == 1:
            s = self.choice([x for x in self.dragged_shapes if x not in shapes])
            t = self.choice(A.ALL_LIGHT_TEXTURES)
            size = A.nominal_size(s, self.rng)
            ka = [(x, y, max((size[0] + env.objects[b].size[0]) / 2,
                             (size[1] + env.objects[b].size[1]) / 2) + 0.01)
                  for b, ((x, y), _) in targets.items()]
            ka += [(x, y, 0.15) for x, y in starts.values()]
            if conflict:
                (x, y), yaw = targets[dragged[0]]
                dist = env.add(s, t, (x, y), float(self.rng.uniform(0, 2 * math.pi)), size=size)
                away, _ = env.sample_pose(size, occupied=[env.aabb_xy(b) for b in dragged],
                                          keep_away=ka)
                goals.append(Goal(dist, away, 0.10, oracle_only=True))
            else:
                xy, yaw = env.sample_pose(size, keep_away=ka)
                dist = env.add(s, t, xy, yaw, size=size)
            env.distractors = [dist]
        goals += [Goal(b, targets[b][0], 0.10) for b in dragged]
        if self.restore:
            goals += [Goal(b, starts[b], 0.10, phase=1) for b in dragged]
        self.set_goals(env, goals)
        self.make_prompt(env, scene)

    def make_prompt(self, env, scene):
        env.prompt = "Rearrange to this {scene}."
        env.prompt_assets = {"scene": scene}

    def check_success(self, env, acted, n_before):
        pending = [g.obj for g in env.goals if not g.oracle_only]
        if env.out_of_workspace(pending):
            return False, True
        if env.goals:
            return False, False
        # the distractor check runs once all goals are done, against the last phase's targets
        last = max(g.phase for g in env.all_goals)
        if env.distractor_failure([g for g in env.all_goals if g.phase == last]):
            return False, True
        return True, False


class RearrangeThenRestore(Rearrange):
    name = "rearrange_then_restore"
    oracle_max_steps = 8
    restore = True

    def make_prompt(self, env, scene):
        env.prompt = "Rearrange objects to this setup {scene} and then restore."
        env.prompt_assets = {"scene": scene}
