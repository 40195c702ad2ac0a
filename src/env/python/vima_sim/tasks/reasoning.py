"""Reasoning: same_shape (put every object of the target's shape into it)."""

from .. import assets as A
from ..core import Goal
from .base import Task


class SameShape(Task):
    name = "same_shape"
    oracle_max_steps = 4

    def reset(self, env):
        bshape, btex = self.choice(self.base_shapes), self.choice(self.base_textures)
        base = env.spawn(bshape, btex, fixed=True)
        dshape = "ring" if A.profile(bshape) == "circle" else "shorter block"
        eps = 0.0875 if bshape == "bowl" else 0.125
        dtexs = [self.choice(self.dragged_textures) for _ in range(2)]
        dragged = [env.spawn(dshape, t, all_bases=True) for t in dtexs]
        ds = self.choice([s for s in self.dragged_shapes if A.profile(s) != A.profile(bshape)])
        dt = self.choice([t for t in self.dragged_textures if t not in dtexs])
        env.distractors = [env.spawn(ds, dt, all_bases=True)]
        self.set_goals(env, [Goal(b, env.xy(base), eps) for b in dragged])
        env.prompt = "Put all objects with the same profile as {base_obj} into it."
        o = env.objects[base]
        env.prompt_assets = {"base_obj": env.object_image(o.shape, o.texture, o.size)}
