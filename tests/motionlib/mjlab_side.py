"""Runs under mjlab's own Python (not Stubborn's): load a motion npz with mjlab's tracking-task
MotionLoader, indexed by the body indexes its G1 tracking task uses, and save what it read.

usage: python mjlab_side.py MOTION.npz OUT.npz   (see tests/motionlib/test_mjlab_loader.py)
"""

import sys

import mujoco
import numpy as np
import torch
from mjlab.asset_zoo.robots.unitree_g1.g1_constants import get_g1_robot_cfg, get_spec
from mjlab.entity import Entity
from mjlab.tasks.tracking.config.g1.env_cfgs import unitree_g1_flat_tracking_env_cfg
from mjlab.tasks.tracking.mdp.commands import MotionLoader

motion_file, out = sys.argv[1:3]
command = unitree_g1_flat_tracking_env_cfg().commands["motion"]
robot = Entity(get_g1_robot_cfg())
# What mjlab's MotionCommand does: the tracked bodies' indexes in its robot's body order.
body_indexes = torch.tensor(robot.find_bodies(command.body_names, preserve_order=True)[0])
motion = MotionLoader(motion_file, body_indexes)
# mjlab's own G1 model posed by the file's root (body 0) and joints: its forward kinematics.
model = get_spec().compile()
data = mujoco.MjData(model)
root = 0
body_ids = [model.body(n).id for n in command.body_names]
fk_pos_w = np.empty(motion.body_pos_w.shape)
for t in range(motion.time_step_total):
    data.qpos[:3] = motion._body_pos_w[t, root].numpy()
    data.qpos[3:7] = motion._body_quat_w[t, root].numpy()
    data.qpos[7:] = motion.joint_pos[t].numpy()  # mjlab's joint order = its model's qpos order
    mujoco.mj_kinematics(model, data)
    fk_pos_w[t] = data.xpos[body_ids]
np.savez(
    out,
    fk_pos_w=fk_pos_w,
    body_names=np.array(command.body_names),
    anchor_body=np.array(command.anchor_body_name),
    body_pos_w=motion.body_pos_w.numpy(),
    body_quat_w=motion.body_quat_w.numpy(),
    joint_pos=motion.joint_pos.numpy(),
    joint_names=np.array(robot.joint_names),
)
