"""Ask a served policy what to do with a pile.

    safepicking piles scene --seed 9000 --out scene.json
    safepicking serve --checkpoint runs/demo/checkpoints &
    .venv-py/bin/python python/examples/plan_pile.py 127.0.0.1:50061 scene.json
"""

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from safepicking_client import Observation, PolicyClient  # noqa: E402


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    address, path = sys.argv[1], sys.argv[2]
    with open(path) as f:
        scene = json.load(f)
    o = scene["observation"]
    c = len(scene["classes"])
    obs = Observation(
        heights=np.array(o["heights"], dtype=np.float32).reshape(128, 128),
        target_mask=np.array(o["target_mask"], dtype=np.uint8).reshape(128, 128),
        objects=np.array(o["objects"], dtype=np.float32).reshape(8, 1 + c + 7),
        object_mask=np.array(o["object_mask"], dtype=bool),
        ee_history=np.array(o["ee_history"], dtype=np.float32).reshape(5, 7),
        grasp_xy=tuple(o["grasp_xy"]),
    )
    with PolicyClient(address) as client:
        info = client.info()
        print(f"policy: {info.model} ({info.action_set}, {info.num_actions} actions), version {info.version}")
        first = client.act(obs)
        print(f"first action {first.action}: motion {np.round(first.motion, 4).tolist()}, "
              f"Q {first.q_values[first.action]:.4f}")
        objects = [(ob["class"], ob["pose"]) for ob in scene["objects"]]
        plan = client.plan(objects, scene["target"], scene["grasp"])
        print(f"plan for pile {scene['seed']}, target {scene['target']} "
              f"({scene['classes'][scene['objects'][scene['target']]['class']]}):")
        print(f"  start  {np.round(plan.start[:3], 4).tolist()}")
        for k, (a, tool) in enumerate(zip(plan.actions, plan.tools)):
            print(f"  step {k + 1:2d} action {a:3d} -> tool {np.round(tool[:3], 4).tolist()}")
        print(f"  {len(plan.actions)} steps, simulated translation of the other objects "
              f"{plan.translation:.4f} m")


if __name__ == "__main__":
    main()
