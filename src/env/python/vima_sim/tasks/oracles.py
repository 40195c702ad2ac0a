"""The privileged oracles: pick a point of the pending goal's object and place it on the
target (GoalOracle), or push cubes into the zone (SweepOracle)."""

import math

import numpy as np
import pybullet as p

from .. import assets as A
from ..core import BOUNDS_HIGH, BOUNDS_LOW, PLACE_HEIGHT, clip_action, wrap_angle, yaw_quat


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
        dyaw = 0.0 if g.yaw is None else wrap_angle(g.yaw - yaw)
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
