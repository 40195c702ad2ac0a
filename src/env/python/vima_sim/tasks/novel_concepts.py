"""Novel concepts: novel_noun, novel_adj and twist (words defined by the prompt's images)."""

import math

from .. import assets as A
from ..core import Goal, wrap_angle
from .base import Task
from .instruction_following import VisualManipulation


class NovelNoun(VisualManipulation):
    name = "novel_noun"

    def distractor_pool(self, dshape, bshape):
        pool = super().distractor_pool(dshape, bshape)
        return [(s, t) for s, t in pool if s not in (dshape[0], bshape[0])]

    def make_prompt(self, env, base, dragged):
        words = list(self.rng.permutation(["dax", "blicket", "wug", "zup"])[:2])
        wd, wb = str(words[0]), str(words[1])
        defs = [f"This is a {wd} {{dragged_obj_1}}.", f"This is a {wb} {{base_obj}}."]
        if self.rng.random() < 0.5:
            defs.reverse()
        env.prompt = " ".join(defs + [f"Put a {wd} into a {wb}."])
        ob, od = env.objects[base], env.objects[dragged]
        env.prompt_assets = {
            "dragged_obj_1": env.object_image(od.shape, od.texture, od.size, gray=True),
            "base_obj": env.object_image(ob.shape, ob.texture, ob.size, gray=True),
        }


class NovelAdj(Task):
    name = "novel_adj"
    oracle_max_steps = 3

    def reset(self, env):
        adj = self.choice(["daxer", "blicker", "modier", "kobar"])
        kind = self.choice(["height", "color"])
        side = int(self.rng.integers(2))  # height: 0 shorter, 1 taller; colour: 0 lighter, 1 darker
        less = self.rng.random() < 0.5

        def attrs(tex):
            """(blicker, less blicker) as (texture, z scale) pairs."""
            light = tex[5:] if tex.startswith("dark ") else tex
            dark = "dark " + light
            if kind == "height":
                r = float(self.rng.uniform(0.3, 0.4))
                short, tall = (tex, r), (tex, r + 2.0)
                return (short, tall) if side == 0 else (tall, short)
            return ((light, 1.0), (dark, 1.0)) if side == 0 else ((dark, 1.0), (light, 1.0))

        assets = {}
        for i in range(1, 4):
            shape = self.choice(self.dragged_shapes)
            bl, lb = attrs(self.choice(self.dragged_textures))
            size = A.nominal_size(shape, self.rng)
            assets[f"demo_blicker_obj_{i}"] = env.object_image(shape, bl[0], size, scale_z=bl[1])
            assets[f"demo_less_blicker_obj_{i}"] = env.object_image(shape, lb[0], size,
                                                                    scale_z=lb[1])
        bshape, btex = self.choice(self.base_shapes), self.choice(self.base_textures)
        base = env.spawn(bshape, btex, fixed=True)
        dshape = self.choice(self.dragged_shapes)
        bl, lb = attrs(self.choice(self.dragged_textures))
        mine, other = (lb, bl) if less else (bl, lb)
        size = A.nominal_size(dshape, self.rng)
        dragged = env.spawn(dshape, mine[0], size=size, scale_z=mine[1])
        conf = env.spawn(dshape, other[0], size=size, scale_z=other[1])
        env.distractors = [conf]
        self.set_goals(env, [Goal(dragged, env.xy(base), 0.10)])
        demo = " ".join(f"{{demo_blicker_obj_{i}}} is {adj} than {{demo_less_blicker_obj_{i}}}."
                        for i in range(1, 4))
        env.prompt = demo + f" Put the {'less ' if less else ''}{adj} {{dragged_obj}} into the {{base_obj}}."
        ob = env.objects[base]
        assets["dragged_obj"] = env.object_image(dshape, mine[0], size, gray=True)
        assets["base_obj"] = env.object_image(ob.shape, ob.texture, ob.size, gray=True)
        env.prompt_assets = assets


class Twist(Task):
    name = "twist"
    oracle_max_steps = 5

    def reset(self, env):
        n = int(self.rng.integers(1, 3))
        angle = 30 * int(self.rng.integers(1, 12))
        dtex = self.choice(self.dragged_textures)
        others = [t for t in self.dragged_textures if t != dtex]
        dragged = [env.spawn(self.choice(self.dragged_shapes), dtex, hollow=False)
                   for _ in range(n)]
        env.distractors = [env.spawn(self.choice(self.dragged_shapes), self.choice(others),
                                     hollow=False) for _ in range(3 - n)]
        goals = []
        for b in dragged:
            pos, yaw = env.pose(b)
            goals.append(Goal(b, pos, 0.05, yaw=wrap_angle(yaw - math.radians(angle))))
        self.set_goals(env, goals)
        assets, parts = {}, []
        for i in range(1, 4):
            o = env.objects[self.choice(dragged)]
            tex = self.choice(others)
            xy = (float(self.rng.uniform(0.4375, 0.5625)), float(self.rng.uniform(-0.375, 0.375)))
            th = float(self.rng.uniform(0, 2 * math.pi))
            assets[f"before_twist_{i}"] = env.scene_image(
                [(o.shape, tex, xy, th, o.size, 1.0, 0.0)])
            assets[f"after_twist_{i}"] = env.scene_image(
                [(o.shape, tex, xy, th - math.radians(angle), o.size, 1.0, 0.0)])
            parts.append(f"From {{before_twist_{i}}} to {{after_twist_{i}}}.")
        env.prompt = ("\"Twist\" is defined as rotating object a specific angle. For examples: "
                      + " ".join(parts) + f" Now twist all {dtex} objects.")
        env.prompt_assets = assets
