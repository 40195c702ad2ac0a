"""Scene, cameras, fast primitives, goal bookkeeping: everything the 13 tasks share."""

import math
import warnings

import numpy as np
import pybullet as p

from . import assets as A

H, W = 128, 256
VIEWS = ("front", "top")
BOUNDS_LOW = np.array([0.25, -0.5], np.float32)
BOUNDS_HIGH = np.array([0.75, 0.5], np.float32)
ACTION_KEYS = ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation")
PLACE_HEIGHT = 0.32
SETTLE_SPEED = 5e-3
MAX_SETTLE_STEPS = 400


def _camera(eye, euler, focal, near, far):
    quat = p.getQuaternionFromEuler(euler)
    rot = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    look = rot @ np.array([0.0, 0.0, 1.0])
    up = rot @ np.array([0.0, -1.0, 0.0])
    view = p.computeViewMatrix(eye, (np.array(eye) + look).tolist(), up.tolist())
    fovy = math.degrees(2 * math.atan((H / 2) / focal))
    proj = p.computeProjectionMatrixFOV(fovy, W / H, near, far)
    return view, proj


CAMERAS = {
    "front": _camera((1000.41, 0.0, 1000.0), (math.pi / 4, math.pi, -math.pi / 2), 355555.0,
                     900.0, 10001.0),
    "top": _camera((0.5, 0.0, 1000.0), (0.0, math.pi, -math.pi / 2), 250980.0, 900.0, 1001.0),
}


def yaw_quat(yaw):
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def wrap_angle(a):
    """`a` in [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def quat_yaw(q):
    x, y, z, w = (float(v) for v in q)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_error(a, b, sym):
    """|a - b| modulo the symmetry, folded into [0, sym/2]."""
    if sym <= 0:
        return 0.0
    d = (a - b) % sym
    return min(d, sym - d)


def render(client, views=VIEWS, blank=False):
    if blank:
        # No camera: the images' shapes and dtypes, all zero ("blind" runs of the oracle).
        return ({v: np.zeros((3, H, W), np.uint8) for v in views},
                {v: np.zeros((H, W), np.uint8) for v in views})
    rgb, segm = {}, {}
    for v in views:
        view, proj = CAMERAS[v]
        _, _, px, _, seg = p.getCameraImage(W, H, view, proj, shadow=0,
                                            renderer=p.ER_TINY_RENDERER,
                                            physicsClientId=client)
        px = np.asarray(px, np.uint8).reshape(H, W, 4)
        rgb[v] = np.ascontiguousarray(px[:, :, :3].transpose(2, 0, 1))
        # Body unique id, low 8 bits: "no hit" (-1) becomes 255 as upstream.
        segm[v] = (np.asarray(seg, np.int64).reshape(H, W) & 0xFF).astype(np.uint8)
    return rgb, segm


class Builder:
    """Creates bodies from `assets.parts_3d` in one pybullet client."""

    def __init__(self, client):
        self.client = client
        self.textures = {}

    def texture(self, name):
        if name not in self.textures:
            path = A.texture_file(name)
            self.textures[name] = (p.loadTexture(path, physicsClientId=self.client)
                                   if path else None)
        return self.textures[name]

    def clear(self):
        self.textures = {}

    def body(self, shape, size, texture, pos, yaw, mass=0.1, collision=True, scale_z=1.0,
             scaling=1.0, gray=False, orn=None):
        """Returns (body id, half height). `pos` is the xy centre and the z of the bottom."""
        parts, hz = A.parts_3d(shape, size, scale_z)
        c = self.client
        if len(parts) == 1 and parts[0][0] == "prism":
            _, pts, phz, off = parts[0]
            verts, idx, norms, uvs = _prism_mesh([(x * scaling, y * scaling) for x, y in pts],
                                                 phz * scaling)
            vis = p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=idx, normals=norms,
                                      uvs=uvs, physicsClientId=c)
            col = (p.createCollisionShape(p.GEOM_MESH, vertices=verts, physicsClientId=c)
                   if collision else -1)
        else:
            kinds, half, radii, lengths, fpos, forn = [], [], [], [], [], []
            for part in parts:
                if part[0] == "box":
                    _, he, off, pyaw = part
                    kinds.append(p.GEOM_BOX)
                    half.append([v * scaling for v in he])
                    radii.append(0.0)
                    lengths.append(0.0)
                else:
                    _, r, phz, off = part
                    pyaw = 0.0
                    kinds.append(p.GEOM_CYLINDER)
                    half.append([0.0, 0.0, 0.0])
                    radii.append(r * scaling)
                    lengths.append(2 * phz * scaling)
                fpos.append([v * scaling for v in off])
                forn.append(list(yaw_quat(pyaw)))
            vis = p.createVisualShapeArray(kinds, halfExtents=half, radii=radii, lengths=lengths,
                                           visualFramePositions=fpos,
                                           visualFrameOrientations=forn, physicsClientId=c)
            col = -1
            if collision:
                col = p.createCollisionShapeArray(kinds, halfExtents=half, radii=radii,
                                                  lengths=lengths, collisionFramePositions=fpos,
                                                  collisionFrameOrientations=forn,
                                                  physicsClientId=c)
        hz *= scaling
        quat = orn if orn is not None else yaw_quat(yaw)
        bid = p.createMultiBody(mass, col, vis, [pos[0], pos[1], pos[2] + hz], quat,
                                physicsClientId=c)
        if gray:
            p.changeVisualShape(bid, -1, rgbaColor=[v / 255 for v in A.PLAIN["gray"]] + [1],
                                physicsClientId=c)
        else:
            tex = self.texture(texture)
            if tex is None:
                p.changeVisualShape(bid, -1, rgbaColor=[v / 255 for v in A.PLAIN[texture]] + [1],
                                    physicsClientId=c)
            else:
                p.changeVisualShape(bid, -1, rgbaColor=[1, 1, 1, 1], textureUniqueId=tex,
                                    physicsClientId=c)
        if collision and mass > 0:
            p.changeDynamics(bid, -1, lateralFriction=0.5 if shape == "small block" else 1.0,
                             rollingFriction=1e-4, physicsClientId=c)
        return bid, hz

    def ground(self):
        """Plane (id 0, a big box drawn light grey) and table (id 1, visual only)."""
        c = self.client
        pv = p.createVisualShape(p.GEOM_BOX, halfExtents=[100, 100, 5], rgbaColor=[1, 1, 1, 1],
                                 physicsClientId=c)
        pc = p.createCollisionShape(p.GEOM_BOX, halfExtents=[100, 100, 5], physicsClientId=c)
        p.createMultiBody(0, pc, pv, [0, 0, -5.001], physicsClientId=c)
        tv = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.25, 0.5, 0.0005],
                                 rgbaColor=[0.2, 0.2, 0.2, 1], physicsClientId=c)
        p.createMultiBody(0, -1, tv, [0.5, 0, -0.0005], physicsClientId=c)


def _prism_mesh(pts, hz):
    """Flat-shaded triangle mesh of a convex polygon extruded to +-hz."""
    verts, idx, norms, uvs = [], [], [], []
    ext = max(max(abs(x), abs(y)) for x, y in pts) * 2

    def add(v, n):
        verts.append(list(v))
        norms.append(list(n))
        uvs.append([v[0] / ext + 0.5, v[1] / ext + 0.5])
        return len(verts) - 1

    top = [add((x, y, hz), (0, 0, 1)) for x, y in pts]
    bot = [add((x, y, -hz), (0, 0, -1)) for x, y in pts]
    for i in range(1, len(pts) - 1):
        idx += [top[0], top[i], top[i + 1], bot[0], bot[i + 1], bot[i]]
    for i in range(len(pts)):
        (x0, y0), (x1, y1) = pts[i], pts[(i + 1) % len(pts)]
        n = (y1 - y0, x0 - x1, 0.0)
        ln = math.hypot(n[0], n[1])
        n = (n[0] / ln, n[1] / ln, 0.0)
        a, b = add((x0, y0, -hz), n), add((x1, y1, -hz), n)
        c, d = add((x1, y1, hz), n), add((x0, y0, hz), n)
        idx += [a, b, c, a, c, d]
    return verts, idx, norms, uvs


class SampleError(ValueError):
    pass


class Obj:
    """A task object and the records the benchmark keeps about it."""

    def __init__(self, bid, shape, texture, size, fixed, hz, scale_z=1.0):
        self.id, self.shape, self.texture, self.size = bid, shape, texture, size
        self.fixed, self.hz, self.scale_z = fixed, hz, scale_z


class Goal:
    """One latched sub-goal: `obj` within `eps` of `pos` (and of `yaw` when given)."""

    def __init__(self, obj, pos, eps, yaw=None, oracle_only=False, phase=0):
        self.obj, self.pos, self.eps, self.yaw = obj, tuple(pos[:2]), eps, yaw
        self.oracle_only, self.phase = oracle_only, phase


class Env:
    """The episode env: the VIMA-Bench `VIMAEnvBase` interface on a fast, kinematic robot."""

    def __init__(self, task, modalities, seed):
        if "depth" in modalities:
            raise AssertionError("depth is not supported")
        self.task = task
        self.modalities = list(modalities)
        # False: every image is blank (set by the harness for oracle runs that read none).
        self.render_images = True
        self.client = p.connect(p.DIRECT)
        self.aux = p.connect(p.DIRECT)  # prompt images: one reused client, reset per image
        self.build = Builder(self.client)
        self.aux_build = Builder(self.aux)
        self.prompt, self.prompt_assets, self.meta_info = None, None, {}
        self.seed(seed)

    # -- seeding (upstream: seed() re-seeds, reset() continues the stream) --------------------
    def seed(self, seed=None):
        self._seed = seed
        self.rng = np.random.default_rng(seed)
        self.task.rng = self.rng
        return seed

    @property
    def global_seed(self):
        return self._seed

    @global_seed.setter
    def global_seed(self, seed):
        self.seed(seed)

    @property
    def oracle_max_steps(self):
        return self.task.oracle_max_steps

    def close(self):
        for c in (self.client, self.aux):
            try:
                p.disconnect(physicsClientId=c)
            except p.error:
                pass

    # -- reset / step -------------------------------------------------------------------------
    def reset(self):
        c = self.client
        p.resetSimulation(physicsClientId=c)
        self.build.clear()
        p.setGravity(0, 0, -9.8, physicsClientId=c)
        p.setTimeStep(1.0 / 240, physicsClientId=c)
        self.build.ground()
        # Ids 2.. stand for the robot and its tool, so task objects get upstream's ids.
        # They have no visual shape, like the hidden arm upstream.
        self.ur5 = p.createMultiBody(0, -1, -1, [0, 0, 0], physicsClientId=c)
        if self.task.ee == "spatula":
            blade = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.0025, 0.025, 0.015],
                                           physicsClientId=c)
            self.spatula = p.createMultiBody(0.5, blade, -1, [0.0, 0.0, 0.5], physicsClientId=c)
            p.changeDynamics(self.spatula, -1, lateralFriction=0.3, physicsClientId=c)
            self.spatula_cid = p.createConstraint(self.spatula, -1, -1, -1, p.JOINT_FIXED,
                                                  [0, 0, 0], [0, 0, 0], [0.0, 0.0, 0.5],
                                                  physicsClientId=c)
            self.robot_components = [self.ur5, self.spatula]
        else:
            base = p.createMultiBody(0, -1, -1, [0, 0, 0], physicsClientId=c)
            head = p.createMultiBody(0, -1, -1, [0, 0, 0], physicsClientId=c)
            self.robot_components = [self.ur5, base, head]
        self.objects = {}
        self.goals, self.all_goals, self.distractors = [], [], []
        self.failed_now = False
        self.task.reset(self)
        self.meta_info = {
            "end_effector_type": self.task.ee,
            "n_objects": len(self.objects),
            "difficulty": "easy",
            "views": list(VIEWS),
            "modalities": self.modalities,
            "seed": self._seed,
            "action_bounds": {"low": BOUNDS_LOW.copy(), "high": BOUNDS_HIGH.copy()},
            "robot_components": list(self.robot_components),
            "obj_id_to_info": {i: _obj_info(o) for i, o in self.objects.items()},
        }
        # Settle once; oracle-only goals are kept (an agent's first step drops them).
        obs, _, _, _ = self.step(None, skip_oracle=False)
        return obs

    def step(self, action=None, skip_oracle=True):
        if action is not None:
            action = _check_action(action)
            if self.task.ee == "spatula":
                self._push(action)
            else:
                self._pick_place(action)
        self._settle()
        n_before = len(self.goals)
        self.task.update_goals(self, skip_oracle)
        success, failure = self.task.check_success(self, action is not None, n_before)
        info = {"prompt": self.prompt, "success": bool(success), "failure": bool(failure)}
        return self._obs(), 0, bool(success or failure), info

    def _obs(self):
        rgb, segm = render(self.client, blank=not self.render_images)
        obs = {}
        if "rgb" in self.modalities:
            obs["rgb"] = rgb
        if "segm" in self.modalities:
            obs["segm"] = segm
        obs["ee"] = 1 if self.task.ee == "spatula" else 0
        return obs

    # -- objects --------------------------------------------------------------------------------
    def add(self, shape, texture, pos, yaw, fixed=False, size=None, scale_z=1.0, z=0.0):
        size = size or A.nominal_size(shape, self.rng)
        collision = shape not in ("line", "three-sided rectangle")
        mass = 0.0 if fixed else (0.001 if shape == "small block" else 0.1)
        if shape in ("block", "shorter block"):
            mass = 0.01 if not fixed else 0.0
        bid, hz = self.build.body(shape, size, texture, (pos[0], pos[1], z), yaw, mass=mass,
                                  collision=collision, scale_z=scale_z)
        self.objects[bid] = Obj(bid, shape, texture, size, fixed, hz, scale_z)
        return bid

    def pose(self, bid):
        pos, orn = p.getBasePositionAndOrientation(bid, physicsClientId=self.client)
        return np.array(pos), quat_yaw(orn)

    def xy(self, bid):
        return self.pose(bid)[0][:2]

    def teleport(self, bid, xy, yaw):
        """Moves a resting object to (xy, yaw), standing on the table."""
        o = self.objects[bid]
        p.resetBasePositionAndOrientation(bid, [xy[0], xy[1], o.hz], yaw_quat(yaw),
                                          physicsClientId=self.client)

    def aabb_xy(self, bid):
        lo, hi = p.getAABB(bid, physicsClientId=self.client)
        return ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (hi[0] - lo[0]) / 2,
                (hi[1] - lo[1]) / 2)

    # -- spawning --------------------------------------------------------------------------------
    def sample_pose(self, size, occupied=None, keep_away=(), tries=400):
        """A random free pose, as the benchmark's eroded top-down free-space sampler.

        occupied: list of (cx, cy, hx, hy) boxes (default: the AABBs of all task objects).
        keep_away: list of (x, y, min_dist): centres closer than min_dist are rejected (the
        benchmark's hollow check and rearrange's target exclusion).
        """
        if occupied is None:
            occupied = [self.aabb_xy(b) for b in self.objects]
        half = math.hypot(size[0], size[1]) / 2
        try:
            return self._sample(half, occupied, keep_away, tries)
        except SampleError:
            # Crowded scenes (a full row in follow_order): fall back to the real footprint
            # instead of the nominal diagonal, which is up to 40% larger.
            return self._sample(min(half, 0.065), occupied, keep_away, tries)

    def _sample(self, half, occupied, keep_away, tries):
        pix = 0.003125  # the sampler works on a 3.125 mm grid with a 1-pixel occupied border
        lo = np.array([0.25 + pix + half, -0.5 + pix + half])
        hi = np.array([0.75 - pix - half, 0.5 - pix - half])
        if np.any(lo >= hi):
            raise SampleError("object does not fit")
        cand = self.rng.uniform(lo, hi, size=(tries, 2))
        ok = np.ones(tries, bool)
        for cx, cy, hx, hy in occupied:
            ok &= ~((np.abs(cand[:, 0] - cx) < half + hx) & (np.abs(cand[:, 1] - cy) < half + hy))
        for x, y, d in keep_away:
            ok &= np.hypot(cand[:, 0] - x, cand[:, 1] - y) > d
        yaw = float(self.rng.uniform(0, 2 * math.pi))
        good = np.flatnonzero(ok)
        if len(good) == 0:
            raise SampleError("no free pose")
        return (float(cand[good[0], 0]), float(cand[good[0], 1])), yaw

    def hollow_keep_away(self, size, only_hollow=True):
        """The benchmark's `if_in_hollow_object` exclusion around frames and squares."""
        out = []
        for o in self.objects.values():
            if o.shape in A.HOLLOW or (not only_hollow and o.shape in A.BASE_TYPES):
                x, y = self.xy(o.id)
                d = max((size[0] + o.size[0]) / 2, (size[1] + o.size[1]) / 2) + 0.01
                out.append((x, y, d))
        return out

    def spawn(self, shape, texture, fixed=False, size=None, hollow=True, keep_away=(),
              all_bases=False, scale_z=1.0):
        size = size or A.nominal_size(shape, self.rng)
        ka = list(keep_away)
        if hollow:
            ka += self.hollow_keep_away(size, only_hollow=not all_bases)
        if shape in A.HOLLOW:
            # the reverse direction: a new frame/square must not enclose an existing object
            for o in self.objects.values():
                x, y = self.xy(o.id)
                ka.append((x, y, max((size[0] + o.size[0]) / 2, (size[1] + o.size[1]) / 2) + 0.01))
        xy, yaw = self.sample_pose(size, keep_away=ka)
        return self.add(shape, texture, xy, yaw, fixed=fixed, size=size, scale_z=scale_z)

    # -- prompt images ---------------------------------------------------------------------------
    def object_image(self, shape, texture, size=None, gray=False, scaling=1.0, scale_z=1.0):
        c = self.aux
        p.resetSimulation(physicsClientId=c)
        self.aux_build.clear()
        size = size or A.nominal_size(shape, self.rng)
        self.aux_build.body(shape, size, texture, (0.5, 0.0, 0.0), math.pi / 2, mass=0.0,
                            collision=False, scaling=scaling, gray=gray, scale_z=scale_z)
        rgb, segm = render(c, blank=not self.render_images)
        segm = dict(segm)
        segm["obj_info"] = {"obj_id": 0, "obj_name": shape,
                            "obj_color": "gray" if gray else texture}
        return {"rgb": rgb, "segm": segm, "placeholder_type": "object"}

    def scene_image(self, items):
        """items: (shape, texture, (x, y), yaw, size, scale_z, z_bottom)."""
        c = self.aux
        p.resetSimulation(physicsClientId=c)
        self.aux_build.clear()
        self.aux_build.ground()
        info = []
        for shape, texture, xy, yaw, size, scale_z, z in items:
            bid, _ = self.aux_build.body(shape, size, texture, (xy[0], xy[1], z), yaw, mass=0.0,
                                         collision=False, scale_z=scale_z)
            info.append({"obj_id": bid, "obj_name": shape, "obj_color": texture})
        rgb, segm = render(c, blank=not self.render_images)
        segm = dict(segm)
        segm["obj_info"] = info
        return {"rgb": rgb, "segm": segm, "placeholder_type": "scene"}

    def item(self, bid, xy=None, yaw=None, z=0.0):
        """A scene-image item for an existing object (optionally at another pose)."""
        o = self.objects[bid]
        cur_xy, cur_yaw = self.xy(bid), self.pose(bid)[1]
        return (o.shape, o.texture, cur_xy if xy is None else xy,
                cur_yaw if yaw is None else yaw, o.size, o.scale_z, z)

    # -- physics -----------------------------------------------------------------------------------
    def _settle(self, max_steps=MAX_SETTLE_STEPS):
        c = self.client
        movers = [b for b, o in self.objects.items() if not o.fixed]
        for i in range(max_steps):
            p.stepSimulation(physicsClientId=c)
            self.task.on_physics_step(self, i)
            if i % 4 == 3:
                if all(np.linalg.norm(p.getBaseVelocity(b, physicsClientId=c)[0]) < SETTLE_SPEED
                       for b in movers):
                    return

    def surface_z(self, points, exclude):
        """Highest surface below each xy point (rays from above), ignoring `exclude`."""
        c = self.client
        frm = [[x, y, 1.0] for x, y in points]
        to = [[x, y, -0.01] for x, y in points]
        best = -0.001
        for hit in p.rayTestBatch(frm, to, physicsClientId=c):
            if hit[0] >= 0 and hit[0] != exclude and hit[0] not in self.robot_components:
                best = max(best, hit[3][2])
        return best

    def first_hit(self, xy):
        """Body under the suction cup at xy: the first one a vertical ray meets."""
        hit = p.rayTest([xy[0], xy[1], PLACE_HEIGHT], [xy[0], xy[1], -0.01],
                        physicsClientId=self.client)[0]
        return hit[0], hit[3]

    def _pick_place(self, a):
        """Kinematic suction: attach what is under pose0, carry it rigidly, lower to contact."""
        bid, _ = self.first_hit(a["pose0_position"])
        o = self.objects.get(bid)
        if o is None or o.fixed:
            return  # nothing graspable: upstream releases and returns without placing
        c = self.client
        pos, orn = p.getBasePositionAndOrientation(bid, physicsClientId=c)
        lo, _ = p.getAABB(bid, physicsClientId=c)
        bottom = pos[2] - lo[2]
        dyaw = quat_yaw(a["pose1_rotation"]) - quat_yaw(a["pose0_rotation"])
        rot = np.array([[math.cos(dyaw), -math.sin(dyaw)], [math.sin(dyaw), math.cos(dyaw)]])
        pick = np.asarray(a["pose0_position"], np.float64)
        place = np.asarray(a["pose1_position"], np.float64)
        new_xy = place + rot @ (np.array(pos[:2]) - pick)
        _, dq = p.multiplyTransforms([0, 0, 0], yaw_quat(dyaw), [0, 0, 0], orn)
        # Lift it out of the world, then find the first contact below its new footprint.
        p.resetBasePositionAndOrientation(bid, [new_xy[0], new_xy[1], 5.0], dq, physicsClientId=c)
        lo, hi = p.getAABB(bid, physicsClientId=c)
        gx = np.linspace(lo[0] + 0.004, hi[0] - 0.004, 5)
        gy = np.linspace(lo[1] + 0.004, hi[1] - 0.004, 5)
        pts = [(x, y) for x in gx for y in gy]
        local = [self._inside(bid, pt) for pt in pts]
        pts = [pt for pt, inside in zip(pts, local) if inside] or pts
        z = self.surface_z(pts, bid) + bottom + 0.002
        p.resetBasePositionAndOrientation(bid, [new_xy[0], new_xy[1], z], dq, physicsClientId=c)
        p.resetBaseVelocity(bid, [0, 0, 0], [0, 0, 0], physicsClientId=c)

    def _inside(self, bid, xy):
        hit = p.rayTest([xy[0], xy[1], 6.0], [xy[0], xy[1], 4.0], physicsClientId=self.client)[0]
        return hit[0] == bid

    def _push(self, a):
        """Kinematic spatula: a constraint-driven blade slides along the table."""
        c = self.client
        p0 = np.asarray(a["pose0_position"], np.float64)
        p1 = np.asarray(a["pose1_position"], np.float64)
        d = p1 - p0
        n = np.linalg.norm(d)
        if n < 1e-6:
            return
        u = d / n
        start, end = p0 - 0.02 * u, p1 - 0.05 * u
        orn = yaw_quat(math.atan2(u[1], u[0]))
        z = 0.005 + 0.015
        p.resetBasePositionAndOrientation(self.spatula, [start[0], start[1], z], orn,
                                          physicsClientId=c)
        p.resetBaseVelocity(self.spatula, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        length = float(np.dot(end - start, u))
        steps = max(int(length / 0.001), 1)
        for i in range(1, steps + 1):
            tgt = start + u * (length * i / steps)
            p.changeConstraint(self.spatula_cid, [tgt[0], tgt[1], z], orn, maxForce=500,
                               physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
            self.task.on_physics_step(self, i)
        for _ in range(10):
            p.stepSimulation(physicsClientId=c)
        park = [0.0, 0.0, 0.5]
        p.changeConstraint(self.spatula_cid, park, [0, 0, 0, 1], maxForce=500, physicsClientId=c)
        p.resetBasePositionAndOrientation(self.spatula, park, [0, 0, 0, 1], physicsClientId=c)
        p.resetBaseVelocity(self.spatula, [0, 0, 0], [0, 0, 0], physicsClientId=c)

    # -- goal checks (shared rules) ----------------------------------------------------------------
    def matches(self, bid, pos, eps, yaw=None):
        cur, cur_yaw = self.pose(bid)
        if np.hypot(cur[0] - pos[0], cur[1] - pos[1]) >= eps:
            return False
        if yaw is not None:
            sym = A.symmetry(self.objects[bid].shape)
            if sym > 0 and yaw_error(cur_yaw, yaw, sym) >= math.radians(15):
                return False
        return True

    def goal_met(self, g):
        return self.matches(g.obj, g.pos, g.eps, g.yaw)

    def out_of_workspace(self, bids):
        for b in bids:
            x, y = self.xy(b)
            if not (0.25 <= x <= 0.75 and -0.5 <= y <= 0.5):
                return True
        return False

    def distractor_failure(self, goals):
        """The benchmark's distractor check over the given (non-oracle) goals."""
        for d in self.distractors:
            dpos, dyaw = self.pose(d)
            for g in goals:
                if g.oracle_only:
                    continue
                if self.matches(d, g.pos, g.eps, g.yaw):
                    return True
                use_yaw = dyaw if g.yaw is not None else None
                if self.matches(g.obj, dpos[:2], g.eps, use_yaw):
                    return True
        return False


def _obj_info(o):
    return {
        "obj_name": o.shape, "obj_assets": None,
        "obj_size_range": [list(o.size), list(o.size)],
        "obj_from_template": o.shape in ("block", "shorter block", "container", "square",
                                         "small block", "line", "three-sided rectangle"),
        "obj_replace_fn": None, "obj_pose_transform_fn": None, "obj_alias": None,
        "obj_novel_name": None, "obj_template_file": None,
        "obj_symmetry": A.symmetry(o.shape), "obj_profile": A.profile(o.shape),
        "texture_name": o.texture,
        "texture_color_value": [v / 255 for v in A.plain_rgb(o.texture)]
        if A.texture_image(o.texture) is None else None,
        "texture_texture_asset": None if A.texture_image(o.texture) is None else "generated",
        "texture_alias": None, "texture_novel_name": None,
    }


def _check_action(action):
    if set(action) != set(ACTION_KEYS):
        raise AssertionError(f"action keys must be {ACTION_KEYS}, got {sorted(action)}")
    out = {}
    for k in ACTION_KEYS:
        v = action[k]
        if not isinstance(v, np.ndarray):
            warnings.warn(f"{k} is not an ndarray; converting to float32")
            v = np.asarray(v, np.float32)
        if v.dtype != np.float32:
            raise AssertionError(f"{k} must be float32, got {v.dtype}")
        shape = (2,) if k.endswith("position") else (4,)
        if v.shape != shape:
            raise AssertionError(f"{k} must have shape {shape}, got {v.shape}")
        if k.endswith("position"):
            ok = np.all(v >= BOUNDS_LOW) and np.all(v <= BOUNDS_HIGH)
        else:
            ok = np.all(v >= -1) and np.all(v <= 1)
        if not ok:
            raise AssertionError(f"{k} out of the action space: {v}")
        out[k] = v
    return out


def clip_action(pick, place, rot1):
    pick = np.clip(np.asarray(pick, np.float32), BOUNDS_LOW, BOUNDS_HIGH)
    place = np.clip(np.asarray(place, np.float32), BOUNDS_LOW, BOUNDS_HIGH)
    return {"pose0_position": pick.astype(np.float32),
            "pose0_rotation": np.array([0, 0, 0, 1], np.float32),
            "pose1_position": place.astype(np.float32),
            "pose1_rotation": np.clip(np.asarray(rot1, np.float32), -1, 1)}
