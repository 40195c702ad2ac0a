"""The shared base of the tasks: the Level-1 task parameters and the `Task` interface."""

import json
import os

import numpy as np

from .oracles import GoalOracle

with open(os.path.join(os.path.dirname(os.path.dirname(__file__)), "level1.json")) as _f:
    LEVEL1 = json.load(_f)


BASE_OBJ = ["bowl", "frame", "container", "square"]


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
