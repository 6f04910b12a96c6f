"""Physics speed of the G1 model: the robot lying on the floor, one thread, dt 0.005 s.

Prints physics steps/s and the number of contacts, for the model Stubborn builds (the URDF's mesh
collision geoms turned into capsules fitted by MuJoCo's compiler) and for the same model with the
URDF's meshes kept (convex hulls). Usage: python benchmarks/physics_speed.py
"""

import dataclasses
import time

import mujoco
import numpy as np

from stubborn.motionlib.robot import build_mj_model, load_robot_config


def fallen_state(model: mujoco.MjModel) -> mujoco.MjData:
    data = mujoco.MjData(model)
    data.qpos[2] = 0.3
    data.qpos[3:7] = [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]  # lying on its front
    for _ in range(1000):  # let it settle on the floor
        mujoco.mj_step(model, data)
    return data


def main(steps: int = 20000) -> None:
    for mesh_to, label in (("capsule", "fitted capsules"), ("mesh", "URDF meshes (convex hulls)")):
        cfg = dataclasses.replace(load_robot_config(), mesh_to=mesh_to)
        measure(build_mj_model(cfg), f"collision: {label}", steps)


def measure(model: mujoco.MjModel, label: str, steps: int) -> None:
    data = fallen_state(model)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    dt = time.perf_counter() - t0
    bodies_on_floor = {
        model.body(model.geom_bodyid[c.geom[1]]).name for c in data.contact[: data.ncon]
    }
    print(
        f"mj_step, robot on the floor, {label}, 1 thread: {steps / dt:,.0f} steps/s, "
        f"{data.ncon} contacts, pelvis z {data.qpos[2]:.3f} m, bodies touching: {len(bodies_on_floor)}"
    )


if __name__ == "__main__":
    main()
