"""The 13 Level-1 tasks, one module per task family, each with its scene sampling, prompts,
goals, success and failure rules; the oracles in `oracles`."""

from .base import LEVEL1, Task
from .constraints import SweepWithoutExceeding
from .instruction_following import FollowOrder, Rotate, SceneUnderstanding, VisualManipulation
from .memory import ManipulateOldNeighbor, PickInOrderThenRestore
from .novel_concepts import NovelAdj, NovelNoun, Twist
from .oracles import GoalOracle, SweepOracle
from .rearrangement import Rearrange, RearrangeThenRestore
from .reasoning import SameShape


TASKS = {c.name: c for c in [
    VisualManipulation, SceneUnderstanding, Rotate, Rearrange, RearrangeThenRestore, NovelNoun,
    Twist, FollowOrder, SweepWithoutExceeding, SameShape, ManipulateOldNeighbor,
    PickInOrderThenRestore, NovelAdj]}

__all__ = ["LEVEL1", "TASKS", "Task", "GoalOracle", "SweepOracle"]
