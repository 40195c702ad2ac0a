"""vima_sim: the 13 Level-1 tasks of VIMA-Bench, rebuilt on pybullet with fast primitives.

`make(task_name, task_kwargs=None, modalities=None, seed=None)` returns an env with the
benchmark's interface: `seed(s)` / `global_seed`, `reset() -> obs`, `step(action,
skip_oracle=True) -> (obs, 0, done, {"prompt", "success", "failure"})`, `prompt`,
`prompt_assets`, `meta_info`, `task.oracle_max_steps` and `task.oracle(env).act(obs)`.
Observations are rgb (3, 128, 256) uint8 and segm (128, 256) uint8 for the "front" and "top"
cameras, placed as upstream's, plus `ee` (0 suction, 1 spatula).

Written from a behavioural description of the benchmark; no upstream code or asset file is
used. Simplifications against upstream, each chosen to make a step cost milliseconds:

* No arm. The UR5 and the tool exist only as invisible, collision-free bodies that keep the
  segmentation ids of upstream (plane 0, table 1, arm 2, tool 3-4, objects from 5, or 4 with the
  spatula); upstream hides the arm in the images too, so observations are unaffected.
* Suction pick-and-place is kinematic: the first body a vertical ray meets at pose0 is grasped
  if it is a movable task object (else the step does nothing, as upstream's missed grasp); it is
  carried rigidly, turned by yaw(pose1_rotation) - yaw(pose0_rotation) about the pick point,
  lowered until its footprint first touches something (ray casts), released 2 mm above and left
  to settle under physics. No IK, no joint motion, no 5 s motion timeouts. Only the yaw of the
  rotations is used; upstream applies the full quaternion to the tool.
* The spatula push is a constraint-driven blade (5 cm wide) that appears at the start point
  (2 cm behind pose0) at working height and slides 1 mm per physics step to 5 cm before pose1,
  with the line-crossing check every 50 physics steps as upstream; no descent or lift motion.
* Settling: physics steps until every movable object is slower than 5e-3 m/s, at most 400
  steps (upstream: about 1000).
* Shapes are unions of boxes, cylinders and convex prisms with the outlines and real extents of
  the benchmark's meshes (letters as strokes, ring as 12 segments, bowl as a floor and 14 wall
  panels). Collision uses the same parts, so a ring has its hole. The square's collision bars sit
  under its visual bars (upstream stacks them at the centre).
* Textures are 64x64 images drawn with numpy (stripes, polka dots, swirls, paisleys,
  checkerboard, wood, granite, tiles, tiger, rainbow, ...) in the benchmark's colours; plain
  colours are exact. They look similar, not identical.
* Free-pose sampling rejects random candidates against the objects' axis-aligned bounding boxes
  (upstream erodes a rendered top-down mask); same spacing rule, different random stream.
* Prompt images reuse one auxiliary client (reset per image) instead of a new client each.
* rearrange_then_restore: a conflicting distractor is moved away by an oracle-only goal but has
  no oracle-only restore goal; the final distractor check uses the restore targets.
* same_shape uses the intended tolerance (0.0875 m for a bowl base, else 0.125 m) in every
  episode; upstream keeps 0.0875 after its first bowl episode.
* The oracle picks at a uniformly drawn point of the object's top surface found with ray casts
  (upstream: a pixel of the oracle heightmap) and places with the exact offset and yaw. The
  sweep oracle pushes the cube nearest the zone first, aimed so that it stops at the centre.
* Reset failures raise ValueError like upstream; callers retry with seed + 1.
"""

from .core import Env
from .tasks import LEVEL1, TASKS

ALL_TASKS = sorted(TASKS)
PARTITION_TO_SPECS = {"test": {"placement_generalization": LEVEL1}}


def make(task_name, *, task_kwargs=None, modalities=None, seed=None, **_ignored):
    """Builds the env of a Level-1 task (`"group/name"` or `"name"`)."""
    name = task_name.split("/")[-1]
    if name not in TASKS:
        raise KeyError(f"unknown task {task_name!r}; known: {ALL_TASKS}")
    task = TASKS[name](**(task_kwargs or {}))
    return Env(task, modalities or ["rgb", "segm"], seed)
