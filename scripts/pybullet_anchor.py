#!/usr/bin/env python3
"""The PyBullet anchor of `safepicking bench sim` (BENCHMARKS.md).

Runs the reference code's pile procedure (wkentaro/safepicking,
examples/pile_generation/_utils.py `create_pile`) in PyBullet, one thread,
DIRECT mode, on the same YCB meshes as the Rust simulator (`model.urdf` and
`collision_vhacd.obj` of each class folder), then sweeps PyBullet's own
Panda from home down into the settled pile and back with the same joint
interpolation as the Rust benchmark (at most 0.005 rad per physics step).

Rest: the reference waits for a speed below 1e-12 m/s, which PyBullet (whose
bodies do not sleep unless asked) never reaches, so each drop runs its full
1000 steps and each bin move its 100 (--rest reference: about 33 000 steps a
pile). The default (--rest rust) judges rest as `sim::pile` does, with the
same numbers (`PileConfig::default`): mean speeds over a 24-step window below
0.01 m/s and 0.1 rad/s, at least 30 and at most 960 steps after a drop, one
step windows of at most 24 steps after each bin move, at most 1920 steps after
the bin is removed. So pile_s compares the same procedure in both engines.

Prints one JSON object with the same keys as `safepicking bench sim --json`
for the parts it measures: pile_s, pile_steps, pile_steps_per_s,
sweep_steps_per_s.

Usage: pybullet_anchor.py --objects DIR:Class,Class,... [--piles N] [--sweeps N]
"""

import argparse
import json
import os
import sys
import time

import numpy as np
import pybullet as p
import pybullet_data

DT = 1.0 / 240.0
HOME = [0.0, -np.pi / 4, 0.0, -np.pi / 2, 0.0, np.pi / 4, np.pi / 4]


def create_bin(x, y, z, t=0.01):
    """safepicking.pybullet.create_bin: a floor and four walls, fixed."""
    extents = np.array([[x, y, t], [x, t, z], [x, t, z], [t, y, z], [t, y, z]])
    positions = [[0, 0, -z / 2], [0, y / 2, 0], [0, -y / 2, 0], [x / 2, 0, 0], [-x / 2, 0, 0]]
    shape = p.createCollisionShapeArray(
        shapeTypes=[p.GEOM_BOX] * 5,
        halfExtents=(extents / 2).tolist(),
        collisionFramePositions=positions,
    )
    return p.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape, basePosition=[0, 0, z / 2])


def settle(ids, counter, min_steps, max_steps, window):
    """sim::pile::settle: steps until every body's mean speeds over `window`
    steps are below 0.01 m/s and 0.1 rad/s (at least min_steps)."""
    span = window * DT

    def poses():
        return [p.getBasePositionAndOrientation(u) for u in ids]

    start = poses()
    n = 0
    for i in range(max_steps):
        p.stepSimulation()
        counter[0] += 1
        n += 1
        if n < window:
            continue
        now = poses()
        rested = True
        for (p0, q0), (p1, q1) in zip(start, now):
            d = np.linalg.norm(np.subtract(p1, p0))
            dot = min(1.0, abs(float(np.dot(q0, q1))))
            if d >= 0.01 * span or 2.0 * np.arccos(dot) >= 0.1 * span:
                rested = False
                break
        if rested and i + 1 >= min_steps:
            return True
        start = now
        n = 0
    return False


def create_pile(urdfs, num_instances, rs, counter, rest):
    """The reference `create_pile`, counting physics steps in counter[0]."""
    x, y, z = (-0.2, 0.2), (-0.2, 0.2), 0.5
    bin_id = create_bin(x[1] - x[0], y[1] - y[0], z / 2)

    def step():
        p.stepSimulation()
        counter[0] += 1

    ids = []
    classes = rs.choice(len(urdfs), num_instances).tolist()
    while classes:
        c = classes.pop()
        position = rs.uniform([x[0], y[0], z], [x[1], y[1], z])
        q = rs.random((4,))
        q /= np.linalg.norm(q)
        uid = p.loadURDF(urdfs[c], basePosition=position, baseOrientation=q)
        if rest == "rust":
            settle(ids + [uid], counter, 30, 960, 24)
        else:
            for _ in range(1000):
                step()
                if np.linalg.norm(p.getBaseVelocity(uid)[0]) < 1e-12:
                    break
        lo, hi = p.getAABB(bin_id)
        pos, _ = p.getBasePositionAndOrientation(uid)
        if not (lo[0] < pos[0] < hi[0] and lo[1] < pos[1] < hi[1]):
            p.removeBody(uid)
            classes.append(c)
        else:
            ids.append(uid)

    for _ in range(250):
        pos, orn = p.getBasePositionAndOrientation(bin_id)
        p.resetBasePositionAndOrientation(bin_id, [pos[0], pos[1], pos[2] - 0.001], orn)
        if rest == "rust":
            settle(ids, counter, 1, 24, 1)
        else:
            for _ in range(100):
                step()
                if all(np.linalg.norm(p.getBaseVelocity(u)[0]) < 1e-12 for u in ids):
                    break
    p.removeBody(bin_id)
    if rest == "rust":
        settle(ids, counter, 1, 1920, 24)
    return ids


def sweep(sweeps):
    """Home -> low -> home with PyBullet's Panda; returns (steps, seconds)."""
    robot = p.loadURDF(
        os.path.join(pybullet_data.getDataPath(), "franka_panda/panda.urdf"),
        basePosition=[-0.5, 0, 0],
        useFixedBase=True,
    )
    arm = [j for j in range(p.getNumJoints(robot)) if p.getJointInfo(robot, j)[2] == p.JOINT_REVOLUTE][:7]
    ee = 11  # panda_grasptarget
    for j, v in zip(arm, HOME):
        p.resetJointState(robot, j, v)
    low = p.calculateInverseKinematics(
        robot, ee, [0.0, 0.0, 0.05], p.getQuaternionFromEuler([np.pi, 0, 0]), maxNumIterations=200
    )[:7]
    home = np.array(HOME)
    low = np.array(low)
    steps = 0
    t = time.perf_counter()
    for _ in range(sweeps):
        for a, b in ((home, low), (low, home)):
            n = int(np.ceil(np.abs(b - a).max() / 0.005))
            for k in range(1, n + 1):
                q = a + (b - a) * (k / n)
                for j, v in zip(arm, q):
                    p.resetJointState(robot, j, v)
                p.stepSimulation()
                steps += 1
    return steps, time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", required=True, help="DIR:Class,Class,... (YCB class folders under DIR)")
    ap.add_argument("--piles", type=int, default=10)
    ap.add_argument("--sweeps", type=int, default=4)
    ap.add_argument("--rest", choices=("rust", "reference"), default="rust")
    ap.add_argument("--json", help="also write the result here")
    args = ap.parse_args()

    root, _, names = args.objects.partition(":")
    if not names:
        sys.exit("--objects needs DIR:Class,Class,...")
    urdfs = [os.path.join(root, n, "model.urdf") for n in names.split(",")]
    for u in urdfs:
        if not os.path.isfile(u):
            sys.exit(f"no such URDF: {u}")

    p.connect(p.DIRECT)
    total_steps, total_s = 0, 0.0
    for seed in range(args.piles):
        p.resetSimulation()
        p.setGravity(0, 0, -9.8)
        p.setTimeStep(DT)
        p.loadURDF(os.path.join(pybullet_data.getDataPath(), "plane.urdf"))
        counter = [0]
        t = time.perf_counter()
        create_pile(urdfs, 8, np.random.RandomState(seed), counter, args.rest)
        total_s += time.perf_counter() - t
        total_steps += counter[0]
        print(f"pile {seed + 1}/{args.piles}: {counter[0]} steps", file=sys.stderr)
    # The last pile is settled: sweep the arm through it.
    sweep_steps, sweep_s = sweep(args.sweeps)
    out = {
        "pybullet": p.getAPIVersion(),
        "object_set": args.objects,
        "rest": args.rest,
        "pile_s": total_s / args.piles,
        "pile_steps": total_steps / args.piles,
        "pile_steps_per_s": total_steps / total_s,
        "sweep_steps_per_s": sweep_steps / sweep_s,
    }
    print(json.dumps(out, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
