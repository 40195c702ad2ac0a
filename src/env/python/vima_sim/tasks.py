"""The 13 Level-1 tasks: scene sampling, prompts, goals, success/failure rules, oracles."""

import itertools
import json
import math
import os

import numpy as np
import pybullet as p

from . import assets as A
from .core import BOUNDS_HIGH, BOUNDS_LOW, PLACE_HEIGHT, Goal, SampleError, clip_action, yaw_quat

with open(os.path.join(os.path.dirname(__file__), "level1.json")) as _f:
    LEVEL1 = json.load(_f)

BASE_OBJ = ["bowl", "frame", "container", "square"]


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _depth(on, cap):
    """Per cell of the boolean grid `on`: how many rings of cells around it (at most `cap`)
    are all on."""
    depth = np.zeros(on.shape, dtype=int)
    cur = on.copy()
    for k in range(1, cap + 1):
        pad = np.pad(cur, 1, constant_values=False)
        nxt = cur.copy()
        for di in (0, 1, 2):
            for dj in (0, 1, 2):
                nxt &= pad[di:di + cur.shape[0], dj:dj + cur.shape[1]]
        depth[nxt] = k
        cur = nxt
    return depth


def _clearance(on):
    """Per cell of the boolean grid `on` that is on: the distance, in cells, to the nearest
    cell that is off (outside the grid counts as off)."""
    pad = np.pad(on, 1, constant_values=False)
    off = np.argwhere(~pad) - 1
    cells = np.argwhere(on)
    return np.sqrt(((cells[:, None, :] - off[None, :, :]) ** 2).sum(-1)).min(1)


def _top_cells(env, bid, wx, wy):
    """Which points of the grid (`wx`, `wy`) a downward ray meets on `bid`'s top surface (within
    4 mm of its highest hit), or None if no ray meets it."""
    src = [[x, y, PLACE_HEIGHT] for x, y in zip(wx.ravel(), wy.ravel())]
    dst = [[x, y, -0.01] for x, y in zip(wx.ravel(), wy.ravel())]
    rays = p.rayTestBatch(src, dst, physicsClientId=env.client)
    z = np.full(len(rays), -1.0)
    on = np.zeros(len(rays), dtype=bool)
    for i, hit in enumerate(rays):
        if hit[0] == bid:
            on[i], z[i] = True, hit[3][2]
    if not on.any():
        return None
    on &= z > z[on].max() - 0.004
    return on.reshape(wx.shape)


def _box_grid(env, bid, step):
    """A grid of `step` over `bid`'s bounding box: its points (X, Y), which of them are on the
    object's top surface, and which of those lie in the workspace; None if none do."""
    cx, cy, hx, hy = env.aabb_xy(bid)
    X, Y = np.meshgrid(np.arange(cx - hx, cx + hx + 1e-9, step),
                       np.arange(cy - hy, cy + hy + 1e-9, step), indexing="ij")
    on = _top_cells(env, bid, X, Y)
    if on is None:
        return None
    ok = (on & (X >= BOUNDS_LOW[0]) & (X <= BOUNDS_HIGH[0])
          & (Y >= BOUNDS_LOW[1]) & (Y <= BOUNDS_HIGH[1]))
    return (X, Y, on, ok) if ok.any() else None


class GoalOracle:
    """Privileged oracle: pick a point on the first pending goal's object, place so that its
    origin (and yaw, where the goal has one) lands on the target."""

    def __init__(self, env):
        self.env = env

    def act(self, obs, pick="uniform"):
        env = self.env
        goals = env.task.oracle_goals(env)
        if not goals:
            return None
        g = goals[0]
        if pick == "uniform":
            at = self.pick_point(g.obj)
        elif pick == "canonical":
            at = self.canonical_point(g.obj)
        elif pick == "axis":
            at = self.axis_point(g.obj)
        else:
            at = self.central_point(g.obj)
        if at is None:
            return None
        pos, yaw = env.pose(g.obj)
        dyaw = 0.0 if g.yaw is None else _wrap(g.yaw - yaw)
        rot = np.array([[math.cos(dyaw), -math.sin(dyaw)], [math.sin(dyaw), math.cos(dyaw)]])
        place = np.array(g.pos) - rot @ (pos[:2] - at)
        return clip_action(at, place, yaw_quat(dyaw))

    def pick_point(self, bid):
        """A uniformly drawn point of the object's top surface that a suction ray reaches."""
        env = self.env
        cx, cy, hx, hy = env.aabb_xy(bid)
        gx = np.linspace(cx - hx * 0.9, cx + hx * 0.9, 9)
        gy = np.linspace(cy - hy * 0.9, cy + hy * 0.9, 9)
        pts = [(x, y) for x in gx for y in gy
               if BOUNDS_LOW[0] <= x <= BOUNDS_HIGH[0] and BOUNDS_LOW[1] <= y <= BOUNDS_HIGH[1]]
        hits = []
        for x, y in pts:
            b, hit = env.first_hit((x, y))
            if b == bid:
                hits.append((x, y, hit[2]))
        if not hits:
            return None
        top = max(h[2] for h in hits)
        hits = [h for h in hits if h[2] > top - 0.004]
        x, y, _ = hits[int(env.rng.integers(len(hits)))]
        return np.array([x, y])

    def central_point(self, bid, step=0.003, cap=3, quantum=0.006):
        """A deterministic pick point, for demonstrations a policy can imitate: the uniform
        draw gives a ring or a letter targets all over its outline, whose per-axis mean is the
        empty middle. Among top-surface points with at least `cap` grid steps of the object
        around them (else the most), the one nearest the box centre (in `quantum` rings), then
        the smallest x, then y."""
        cx, cy, _, _ = self.env.aabb_xy(bid)
        grid = _box_grid(self.env, bid, step)
        if grid is None:
            return None
        X, Y, on, ok = grid
        depth = _depth(on, cap)
        best = depth[ok].max()
        cand = [(int(np.hypot(X[i, j] - cx, Y[i, j] - cy) / quantum), X[i, j], Y[i, j])
                for i, j in zip(*np.nonzero(ok & (depth == best)))]
        _, x, y = min(cand)
        return np.array([x, y])

    def axis_point(self, bid, step=0.003, share=0.5):
        """A deterministic pick point that is one place of a mirror-symmetric object whatever
        its yaw: among top-surface points within 1.5 grid steps of the shape's mirror axis, those
        with at least `share` of the deepest such point's clearance (the Euclidean distance to
        the nearest point off the object), the one nearest the object's origin, then the
        smallest x, then y. The central rule's choice between two mirror places (the arms of an
        L, the legs of an A) flips with the yaw, and so does its depth, counted in square rings
        of cells (a T's pick jumps between stem and crossing); a point on the mirror axis has no
        mirror twin. Shapes without a mirror axis (and axes the grid misses) get the central
        point."""
        env = self.env
        axis = A.mirror_axis(env.objects[bid].shape)
        if axis is None:
            return self.central_point(bid)
        grid = _box_grid(env, bid, step)
        if grid is None:
            return None
        X, Y, on, ok = grid
        pos, yaw = env.pose(bid)
        a = yaw + axis
        off = np.abs((Y - pos[1]) * math.cos(a) - (X - pos[0]) * math.sin(a))
        ok = ok & (off <= 1.5 * step)
        if not ok.any():
            return self.central_point(bid)
        dist = np.zeros(on.shape)
        dist[on] = _clearance(on) * step
        cand = ok & (dist >= share * dist[ok].max() - 1e-9)
        i, j = min(zip(*np.nonzero(cand)),
                   key=lambda ij: (np.hypot(X[ij] - pos[0], Y[ij] - pos[1]), X[ij], Y[ij]))
        return np.array([X[i, j], Y[i, j]])

    def canonical_point(self, bid, cells=24, cap=3):
        """`central_point` on a grid fixed to the object (its origin, yaw and size) instead of
        the world's, so it is the same point of the object whatever its pose: in world axes the
        choice between two equally central places (the legs of an A, the arms of an L) flips
        with the yaw, and a policy imitating it learns the blend, which misses the object. The
        grid is symmetric about the origin and distances are exact, so such ties always go to
        the smallest object-frame x, then y."""
        env = self.env
        pos, yaw = env.pose(bid)
        size = env.objects[bid].size
        step = max(size[0], size[1]) / cells
        n = int(math.ceil(math.hypot(size[0], size[1]) / step))
        u = step * np.arange(-n, n + 1)
        lx, ly = np.meshgrid(u, u, indexing="ij")
        c, s = math.cos(yaw), math.sin(yaw)
        wx, wy = pos[0] + c * lx - s * ly, pos[1] + s * lx + c * ly
        on = _top_cells(env, bid, wx, wy)
        if on is None:
            return None
        inside = ((wx >= BOUNDS_LOW[0]) & (wx <= BOUNDS_HIGH[0])
                  & (wy >= BOUNDS_LOW[1]) & (wy <= BOUNDS_HIGH[1]))
        depth = _depth(on, cap)
        ok = on & inside
        if not ok.any():
            return None
        best = depth[ok].max()
        i, j = min(zip(*np.nonzero(ok & (depth == best))),
                   key=lambda ij: (np.hypot(lx[ij], ly[ij]), lx[ij], ly[ij]))
        return np.array([wx[i, j], wy[i, j]])


class Task:
    ee = "suction"
    oracle_max_steps = 3
    sequential = False
    name = ""

    def __init__(self, **kwargs):
        spec = dict(LEVEL1.get(self.name, {}))
        spec.update({k: v for k, v in kwargs.items() if v is not None})
        self.dragged_shapes = list(spec.get("possible_dragged_obj", []))
        self.base_shapes = list(spec.get("possible_base_obj", []))
        self.dragged_textures = list(spec.get("possible_dragged_obj_texture", []))
        self.base_textures = list(spec.get("possible_base_obj_texture", []))
        self.rng = np.random.default_rng()
        self.phase = 0

    def choice(self, seq):
        return seq[int(self.rng.integers(len(seq)))]

    def oracle(self, env):
        return GoalOracle(env)

    # goal bookkeeping ---------------------------------------------------------------------------
    def oracle_goals(self, env):
        goals = [g for g in env.goals if g.phase == self.phase]
        return goals[:1] if self.sequential else goals

    def update_goals(self, env, skip_oracle):
        if skip_oracle:
            env.goals = [g for g in env.goals if not g.oracle_only]
        if self.sequential:
            while env.goals and env.goal_met(env.goals[0]):
                env.goals.pop(0)
        else:
            env.goals = [g for g in env.goals if g.phase != self.phase or not env.goal_met(g)]
        if env.goals and not any(g.phase == self.phase for g in env.goals):
            self.phase += 1  # the next phase is evaluated from the next step on

    def check_success(self, env, acted, n_before):
        pending = [g.obj for g in env.goals if not g.oracle_only]
        if env.out_of_workspace(pending):
            return False, True
        if env.distractor_failure([g for g in env.all_goals if not g.oracle_only]):
            return False, True
        return not env.goals, False

    def on_physics_step(self, env, i):
        pass

    def set_goals(self, env, goals):
        env.goals = list(goals)
        env.all_goals = list(goals)
        self.phase = 0


# ---------------------------------------------------------------------------------------------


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
        self.set_goals(env, [Goal(dragged, pos, 0.10, yaw=_wrap(yaw - math.radians(angle)))])
        env.prompt = f"Rotate the {{dragged_obj}} {angle} degrees."
        o = env.objects[dragged]
        env.prompt_assets = {"dragged_obj": env.object_image(o.shape, o.texture, o.size)}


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
            goals.append(Goal(b, pos, 0.05, yaw=_wrap(yaw - math.radians(angle))))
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


class SweepOracle:
    def __init__(self, env, task):
        self.env, self.task = env, task

    def act(self, obs, pick="uniform"):
        env, t = self.env, self.task
        if not env.goals or len(t.achieved) >= t.target:
            return None
        x0, x1, _ = t.zone
        centre = np.array([(x0 + x1) / 2, 0.0])
        # push the cube nearest the zone first, so later pushes do not shove it further
        bid = min(env.goals, key=lambda b: np.linalg.norm(env.xy(b) - centre))
        start = env.xy(bid)
        u = centre - start
        u /= max(np.linalg.norm(u), 1e-6)
        # the blade stops 5 cm short of pose1 and the cube rides 1.75 cm ahead of it
        end = centre + u * 0.0325
        return clip_action(start, end, (0, 0, 0, 1))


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


TASKS = {c.name: c for c in [
    VisualManipulation, SceneUnderstanding, Rotate, Rearrange, RearrangeThenRestore, NovelNoun,
    Twist, FollowOrder, SweepWithoutExceeding, SameShape, ManipulateOldNeighbor,
    PickInOrderThenRestore, NovelAdj]}
