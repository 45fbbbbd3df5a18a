"""What the analysis scripts share about the collected demos: the stage names and the object
each stage acts on, as `seeker eval-roi` counts a hit (crates/seeker-cli/src/eval_roi.rs)."""
import numpy as np

STAGES = ("reach", "grasp", "carry", "place", "release")


def target_object(obs):
    """Index into the demo's `objects` of the stage's target object per frame, [T]: the picked
    object while reaching and grasping, the place target from carrying on (the picked one where
    a task has none)."""
    stage, picked, target = obs["stage"][:], obs["stage_object"][:], obs["stage_target"][:]
    return np.where((target >= 0) & (stage >= 2), target, picked)


def target_boxes(obs, objects):
    """The stage's target object's agentview box per frame, [T, 4]."""
    boxes = np.stack([obs[f"agentview_bbox_{o}"][:] for o in objects], 1)
    obj = target_object(obs)
    return boxes[np.arange(len(obj)), obj]


def inside(box, x, y):
    """Whether points (x, y) lie in boxes [..., 4] (x_min, y_min, x_max, y_max), edges included."""
    return (x >= box[..., 0]) & (x <= box[..., 2]) & (y >= box[..., 1]) & (y <= box[..., 3])
