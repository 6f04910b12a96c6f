"""Harder synthetic LAFAN1 clips for tests and benchmarks: the synthetic walk with a fast, wide
upper body on top, heading turned.

The legs and root keep the walk's planted feet (retarget/synthetic.py); the spine twists and the
arms swing, reach across the body and rise at up to `arm_hz`, so hands come near the torso and
thighs (self-collision avoidance) and joints move fast (speed limits, filter smearing). The whole
clip is turned by `heading` about the vertical.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from stubborn.retarget.bvh import BvhClip
from stubborn.retarget.synthetic import make_lafan1_walk

# (joint, channel index within Z Y X, amplitude deg, frequency factor of arm_hz, phase rad)
_UPPER_BODY = (
    ("Spine1", 1, 12.0, 0.5, 0.0),
    ("Spine2", 1, 10.0, 0.5, 0.3),
    ("LeftArm", 0, 55.0, 1.0, 0.0),
    ("LeftArm", 2, 35.0, 0.7, 1.0),
    ("LeftForeArm", 0, 40.0, 1.3, 0.5),
    ("RightArm", 0, 55.0, 1.0, np.pi),
    ("RightArm", 2, 35.0, 0.7, 2.0),
    ("RightForeArm", 0, 40.0, 1.3, 2.5),
)


def make_varied_clip(seconds: float = 10.0, fps: float = 30.0, seed: int = 0, arm_hz: float = 1.2,
                     heading: float | None = None) -> BvhClip:
    """A LAFAN1-layout BvhClip (Y-up cm): walk + upper-body motion, turned by `heading` rad
    (default: drawn from the seed)."""
    clip = make_lafan1_walk(seconds, fps, seed)
    rng = np.random.default_rng(seed + 1000)
    heading = float(rng.uniform(-np.pi, np.pi)) if heading is None else heading
    t = np.arange(clip.num_frames) / fps
    motion = clip.motion.copy()
    columns = clip.channel_columns()
    for joint, channel, amp, freq, phase in _UPPER_BODY:
        col = columns[clip.joint_names.index(joint)][channel]
        motion[:, col] += amp * np.sin(2 * np.pi * arm_hz * freq * t + phase + rng.uniform(0, 2 * np.pi))
    # Turn about the file's up axis (Y): root positions and the root's orientation.
    turn = Rotation.from_euler("y", heading)
    root = columns[0]
    motion[:, root[:3]] = turn.apply(motion[:, root[:3]])
    euler = Rotation.from_euler("ZYX", motion[:, root[3:6]], degrees=True)
    motion[:, root[3:6]] = np.unwrap((turn * euler).as_euler("ZYX", degrees=True), period=360.0, axis=0)
    offsets = clip.offsets.copy()
    offsets[0] = motion[0, :3]
    return BvhClip(clip.joint_names, clip.parents, offsets, clip.channels, clip.frame_time, motion,
                   path=f"<synthetic varied lafan1 clip seed={seed}>", end_sites=clip.end_sites)
