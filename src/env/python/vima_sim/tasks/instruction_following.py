"""Instruction following: visual_manipulation, scene_understanding, rotate and follow_order."""

import itertools
import math

from .. import assets as A
from ..core import Goal, wrap_angle
from .base import Task


class VisualManipulation(Task):
    name = "visual_manipulation"
    gray_prompt = False

    def distractor_pool(self, dshape, bshape):
        pool = [(s, t) for s in self.dragged_shapes + self.base_shapes
                for t in self.dragged_textures + self.base_textures]
        return [(s, t) for s, t in pool if (s, t) not in (dshape, bshape)]

    def reset(self, env):
        bshape, btex = self.choice(self.base_shapes), self.choice(self.base_textures)
        dshape, dtex = self.choice(self.dragged_shapes), self.choice(self.dragged_textures)
        base = env.spawn(bshape, btex, fixed=True)
        dragged = env.spawn(dshape, dtex)
        s, t = self.choice(self.distractor_pool((dshape, dtex), (bshape, btex)))
        dist = env.spawn(s, t, fixed=s in A.BASE_TYPES)
        env.distractors = [dist]
        self.set_goals(env, [Goal(dragged, env.xy(base), 0.10)])
        self.make_prompt(env, base, dragged)

    def make_prompt(self, env, base, dragged):
        env.prompt = "Put the {dragged_obj_1} into the {base_obj}."
        ob, od = env.objects[base], env.objects[dragged]
        env.prompt_assets = {
            "dragged_obj_1": env.object_image(od.shape, od.texture, od.size),
            "base_obj": env.object_image(ob.shape, ob.texture, ob.size),
        }


class SceneUnderstanding(Task):
    name = "scene_understanding"

    def reset(self, env):
        btex = self.choice(self.base_textures)
        dtex = self.choice([t for t in self.dragged_textures if t != btex])
        bshape, dshape = self.choice(self.base_shapes), self.choice(self.dragged_shapes)
        base = env.spawn(bshape, btex, fixed=True)
        dragged = env.spawn(dshape, dtex)
        d = env.objects[dragged]
        # scene image: the dragged object at a new pose plus one scene distractor
        all_tex = self.dragged_textures + self.base_textures
        sshape = self.choice(self.dragged_shapes + self.base_shapes)
        stex = self.choice([t for t in all_tex if t != dtex])
        ssize = A.nominal_size(sshape, self.rng)
        xy1, yaw1 = env.sample_pose(d.size, occupied=[])
        occ = [(xy1[0], xy1[1], 0.055, 0.055)]
        ka = []
        if sshape in A.HOLLOW:
            ka = [(xy1[0], xy1[1], max((ssize[0] + d.size[0]) / 2, (ssize[1] + d.size[1]) / 2) + 0.01)]
        xy2, yaw2 = env.sample_pose(ssize, occupied=occ, keep_away=ka)
        scene = env.scene_image([(dshape, dtex, xy1, yaw1, d.size, 1.0, 0.0),
                                 (sshape, stex, xy2, yaw2, ssize, 1.0, 0.0)])
        # workspace distractor
        if self.rng.random() < 0.5:
            s = self.choice([x for x in self.dragged_shapes if x != dshape])
            dist = env.spawn(s, dtex)
        else:
            dist = env.spawn(bshape, self.choice([t for t in all_tex if t != btex]), fixed=True)
        env.distractors = [dist]
        self.set_goals(env, [Goal(dragged, env.xy(base), 0.10)])
        env.prompt = f"Put the {dtex} object in {{scene}} into the {btex} object."
        env.prompt_assets = {"scene": scene}


class Rotate(Task):
    name = "rotate"

    def reset(self, env):
        angle = 30 * int(self.rng.integers(1, 6))
        dtex = self.choice(self.dragged_textures)
        dshape = self.choice(self.dragged_shapes)
        dragged = env.spawn(dshape, dtex)
        pos, yaw = env.pose(dragged)
        dist = env.spawn(self.choice(self.dragged_shapes),
                         self.choice([t for t in self.dragged_textures if t != dtex]))
        env.distractors = [dist]
        self.set_goals(env, [Goal(dragged, pos, 0.10, yaw=wrap_angle(yaw - math.radians(angle)))])
        env.prompt = f"Rotate the {{dragged_obj}} {angle} degrees."
        o = env.objects[dragged]
        env.prompt_assets = {"dragged_obj": env.object_image(o.shape, o.texture, o.size)}


class FollowOrder(Task):
    name = "follow_order"
    oracle_max_steps = 4
    sequential = True

    def reset(self, env):
        shape = self.choice(self.dragged_shapes)
        texs = [str(t) for t in self.rng.permutation(self.dragged_textures)[:3]]
        ys = (-0.25, 0.0, 0.25)
        size = A.nominal_size(shape, self.rng)
        pieces = [env.add(shape, t, (0.5, y), 0.0, size=size) for t, y in zip(texs, ys)]
        seqs = []
        for m1 in itertools.permutations(range(3), 2):
            for m2 in itertools.permutations(range(3), 2):
                stacks = [[0], [1], [2]]
                ok = True
                for a, b in (m1, m2):
                    if not stacks[a]:
                        ok = False
                        break
                    stacks[b].append(stacks[a].pop())
                if ok:
                    seqs.append((m1, m2))
        seq = seqs[int(self.rng.integers(len(seqs)))]
        hz2 = env.objects[pieces[0]].hz * 2
        stacks = [[0], [1], [2]]

        def frame():
            items = []
            for col, st in enumerate(stacks):
                for lvl, k in enumerate(st):
                    items.append((shape, texs[k], (0.5, ys[col]), 0.0, size, 1.0, lvl * hz2))
            return env.scene_image(items)

        assets = {"frame_0": frame()}
        goals = []
        for i, (a, b) in enumerate(seq):
            k = stacks[a].pop()
            stacks[b].append(k)
            goals.append(Goal(pieces[k], (0.5, ys[b]), 0.10))
            assets[f"frame_{i + 1}"] = frame()
        dshape = self.choice([s for s in self.dragged_shapes if s != shape])
        env.distractors = [env.spawn(dshape, self.choice(self.dragged_textures))]
        self.set_goals(env, goals)
        env.prompt = "Stack objects in this order {frame_0} {frame_1} {frame_2}."
        env.prompt_assets = assets

    def check_success(self, env, acted, n_before):
        pending = [g.obj for g in env.goals]
        if env.out_of_workspace(pending):
            return False, True
        if acted and env.goals and len(env.goals) == n_before:
            return False, True  # a step that did not complete the next goal
        return not env.goals, False
