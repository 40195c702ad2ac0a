"""Memory: manipulate_old_neighbor and pick_in_order_then_restore (act on what the scene was)."""

import pybullet as p

from .. import assets as A
from ..core import Goal, yaw_quat
from .base import Task


class ManipulateOldNeighbor(Task):
    name = "manipulate_old_neighbor"
    oracle_max_steps = 4

    def reset(self, env):
        xs, ys = (0.375, 0.5, 0.625), (-0.25, 0.0)
        cells = [(r, c) for r in range(3) for c in range(2)]
        target = cells[int(self.rng.integers(6))]
        dirs = {"north": (-1, 0), "south": (1, 0), "west": (0, -1), "east": (0, 1)}
        valid = [d for d, (dr, dc) in dirs.items()
                 if 0 <= target[0] + dr < 3 and 0 <= target[1] + dc < 2]
        direction = self.choice(valid)
        dr, dc = dirs[direction]
        neigh = (target[0] + dr, target[1] + dc)
        rest = [c for c in cells if c not in (target, neigh)]
        empty = rest[int(self.rng.integers(len(rest)))]
        combos = [(s, t) for s in self.dragged_shapes for t in self.dragged_textures]
        pick = self.rng.choice(len(combos), size=6, replace=False)
        bshape, btex = self.choice(self.base_shapes), self.choice(self.base_textures)
        base = env.add(bshape, btex, (0.5, 0.25), 0.0, fixed=True)
        ids = {}
        for (r, c), k in zip(cells, pick):
            if (r, c) == empty:
                continue
            s, t = combos[int(k)]
            ids[(r, c)] = env.add(s, t, (xs[r], ys[c]), 0.0)
        self.neighbour = ids[neigh]
        env.distractors = [b for cell, b in ids.items() if cell not in (target, neigh)]
        self.set_goals(env, [Goal(ids[target], (0.5, 0.25), 0.10),
                             Goal(ids[neigh], (0.5, 0.25), 0.10)])
        env.prompt = ("First put {dragged_obj} into {base_obj} then put the object that was "
                      f"previously at its {direction} into the same {{base_obj}}.")
        od, ob = env.objects[ids[target]], env.objects[base]
        env.prompt_assets = {"dragged_obj": env.object_image(od.shape, od.texture, od.size),
                             "base_obj": env.object_image(ob.shape, ob.texture, ob.size)}

    def check_success(self, env, acted, n_before):
        if len(env.goals) == 1 and env.goals[0].obj != self.neighbour:
            return False, True  # the neighbour arrived first
        return super().check_success(env, acted, n_before)


class PickInOrderThenRestore(Task):
    name = "pick_in_order_then_restore"
    oracle_max_steps = 4
    sequential = True

    def reset(self, env):
        cells = [(x, y) for x in (0.375, 0.625) for y in (-0.25, 0.0, 0.25)]
        order = self.rng.permutation(6)
        bshape = self.choice(self.base_shapes)
        size = A.nominal_size(bshape, self.rng)
        texs = [str(t) for t in self.rng.permutation(self.base_textures)[:6]]
        bases = [env.add(bshape, texs[i], cells[int(order[i])], 0.0, fixed=True, size=size)
                 for i in range(6)]
        orig, t1, t2 = bases[0], bases[1], bases[2]
        dshape, dtex = self.choice(self.dragged_shapes), self.choice(self.dragged_textures)
        ox, oy = env.xy(orig)
        dragged = env.add(dshape, dtex, (ox, oy), 0.0)
        o = env.objects[dragged]
        z = env.surface_z([(ox + dx, oy + dy) for dx in (-0.03, 0, 0.03) for dy in (-0.03, 0, 0.03)],
                          dragged)
        env.teleport(dragged, (ox, oy), 0.0)
        import pybullet as p
        p.resetBasePositionAndOrientation(dragged, [ox, oy, z + o.hz + 0.002], yaw_quat(0.0),
                                          physicsClientId=env.client)
        self.orig_pos = (ox, oy)
        self.set_goals(env, [Goal(dragged, env.xy(b), 0.05) for b in (t1, t2, orig)])
        env.prompt = ("Put {dragged_obj} into {base_obj_1} then {base_obj_2}. Finally restore it "
                      "into its original container.")
        ob1, ob2 = env.objects[t1], env.objects[t2]
        env.prompt_assets = {"dragged_obj": env.object_image(dshape, dtex, o.size),
                             "base_obj_1": env.object_image(bshape, ob1.texture, size),
                             "base_obj_2": env.object_image(bshape, ob2.texture, size)}

    def check_success(self, env, acted, n_before):
        if not env.goals:
            return True, False
        g0 = env.goals[0]
        for g in env.goals[1:]:
            if g.pos == self.orig_pos:
                continue  # resting in the original container is allowed
            if env.goal_met(g):
                return False, True
        if env.out_of_workspace([g0.obj]):
            return False, True
        return False, False
