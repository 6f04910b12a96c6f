"""Terrain: the support boxes a clip's actor stood on, as static boxes in that env's physics.

The retargeter finds the boxes an actor stands or climbs on (LAFAN1's obstacle clips) and the
library stores them per clip (``clips/support``: footprint and top). With terrain on, an env that
starts an episode on a clip gets that clip's boxes placed in its physics (solids from the floor
to the top over the stored footprint, less ``box_margin`` if set,
:func:`~stubborn.motionlib.library.solid_boxes`), and every other box of its pool parked far
below the floor; the boxes stay for the episode, so contacts, rewards, termination and the
fallen-start drop see them. The paper, BeyondMimic and mjlab train on a flat floor only; this is
our addition, on by default when a library has boxes (``enabled``).

Domain randomization of the boxes (off by default): each box's footprint is shifted by
U(-pos_xy, pos_xy) per axis at every reset, and its friction drawn from ``friction`` (else it
takes the floor friction of its env, randomized or not).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...motionlib.library import ClipInfo, solid_boxes


@dataclass
class TerrainCfg:
    enabled: bool | None = None
    """True: each clip's support boxes are in its envs' physics; False: a flat floor only (the
    paper's world); None: True when the library has any support box."""
    pool_size: int | None = None
    """Boxes each env's physics holds; None: the most boxes any clip of the library has. A clip
    with more boxes than this is refused when the env is built."""
    box_margin: float = 0.0
    """m the stored footprints are shrunk by on every side. The retargeter pads the foot points
    (ankle and toe joints) that touched a box by 0.05 m, about the sole's reach beyond them, and
    keeps the robot out of the footprint less that pad; the padded footprint is the area the
    actor's soles stood on, so the box was at least that large: the physics uses it whole. On
    obstacles1_subject1 161-169 s and 79-87 s the reference goes at most 5 and 10 mm into it
    (the soles on its top), as into the shrunk one; 0.05 gives the retargeter's obstacle."""
    pos_xy: float = 0.0
    """Domain randomization: m, each box's footprint shifted by U(-a, a) per horizontal axis."""
    friction: tuple[float, float] | None = None
    """Domain randomization: the boxes' friction coefficient drawn U(lo, hi) per env; None: the
    floor friction of the env."""


class ClipTerrain:
    """Every clip's boxes as tensors: corners lo, hi (C, P, 3) m, world (parked rows have
    lo = hi = 0), and a draw of them for envs starting on given clips."""

    def __init__(
        self, clips: list[ClipInfo], cfg: TerrainCfg, device: torch.device | str, library: str
    ):
        self.cfg = cfg
        counts = [len(c.support) for c in clips]
        most = max(counts, default=0)
        on = cfg.enabled if cfg.enabled is not None else most > 0
        if cfg.pool_size is not None and cfg.pool_size < 0:
            raise ValueError(f"env.terrain.pool_size must be >= 0, got {cfg.pool_size}")
        if cfg.box_margin < 0 or cfg.pos_xy < 0:
            raise ValueError("env.terrain.box_margin and env.terrain.pos_xy must be >= 0 m")
        if cfg.friction is not None and not 0 < cfg.friction[0] <= cfg.friction[1]:
            raise ValueError(f"env.terrain.friction must be 0 < lo <= hi, got {cfg.friction}")
        self.pool_size = P = (most if cfg.pool_size is None else cfg.pool_size) if on else 0
        if on and most > P:
            worst = max(range(len(clips)), key=counts.__getitem__)
            raise ValueError(
                f"{library}: clip {clips[worst].name!r} has {counts[worst]} support boxes, more "
                f"than the terrain pool holds (env.terrain.pool_size = {P}): raise it to at "
                f"least {most} (--set env.terrain.pool_size={most}), or train on a flat floor "
                "(--set env.terrain.enabled=false)"
            )
        self.enabled = on and P > 0
        C = len(clips)
        self.lo = torch.zeros(C, P, 3, device=device)
        self.hi = torch.zeros(C, P, 3, device=device)
        for i, clip in enumerate(clips):
            if self.enabled and clip.support:
                lo, hi = solid_boxes(clip.support, cfg.box_margin)
                self.lo[i, : len(lo)] = torch.as_tensor(lo, dtype=torch.float32)
                self.hi[i, : len(hi)] = torch.as_tensor(hi, dtype=torch.float32)

    def boxes(self, clip_id: int) -> list[dict]:
        """Clip ``clip_id``'s boxes as the physics places them (without randomization), in the
        library's form (footprint lo, hi (2,) m, top m): what a rendering should draw."""
        lo, hi = self.lo[clip_id].tolist(), self.hi[clip_id].tolist()
        return [
            {"lo": a[:2], "hi": b[:2], "top": b[2]}
            for a, b in zip(lo, hi)
            if all(y > x for x, y in zip(a, b))
        ]

    def draw(
        self, clip_ids: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Boxes for envs starting on ``clip_ids`` (E,) long: lo, hi (E, P, 3) m and the boxes'
        friction (E, P) (None: the floor's), randomized as the config says."""
        lo, hi = self.lo[clip_ids], self.hi[clip_ids]
        E, P = lo.shape[:2]
        cfg, dev = self.cfg, lo.device
        if cfg.pos_xy > 0:
            shift = (torch.rand(E, P, 2, generator=generator, device=dev) * 2 - 1) * cfg.pos_xy
            shift = torch.cat([shift, torch.zeros(E, P, 1, device=dev)], dim=-1)
            solid = (hi > lo).all(-1, keepdim=True)
            lo, hi = lo + shift * solid, hi + shift * solid
        friction = None
        if cfg.friction is not None:
            a, b = cfg.friction
            friction = a + (b - a) * torch.rand(E, 1, generator=generator, device=dev).expand(E, P)
        return lo, hi, friction
