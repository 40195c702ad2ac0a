"""vima_sim: the 13 Level-1 tasks of VIMA-Bench, rebuilt on pybullet with fast primitives.

`make(task_name, task_kwargs=None, modalities=None, seed=None)` returns an env with the
benchmark's interface: `seed(s)` / `global_seed`, `reset() -> obs`, `step(action,
skip_oracle=True) -> (obs, 0, done, {"prompt", "success", "failure"})`, `prompt`,
`prompt_assets`, `meta_info`, `task.oracle_max_steps` and `task.oracle(env).act(obs)`.
Observations are rgb (3, 128, 256) uint8 and segm (128, 256) uint8 for the "front" and "top"
cameras, placed as upstream's, plus `ee` (0 suction, 1 spatula).

Written from a behavioural description of the benchmark; no upstream code or asset file is
used. What it simplifies against upstream, and why, is written once, in the project's
docs/simulator.md. The tasks live in `tasks/`, one module per task family.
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
