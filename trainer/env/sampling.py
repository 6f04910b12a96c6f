"""PT + tracking-error-driven adaptive sampling (AdpS), paper Method Eqs. (4)-(6) and Algorithm 1.

Every reference frame t has an unnormalised weight w_t (init 1.0). At a reset the start frame t0 is
drawn from p_t = max(w_t, w_min) / sum_j max(w_j, w_min). When an episode of length T started at t0
ends, its mean keypoint error e_bar (Eq. (4)) decides the increments on the frames it covered,
[t0, t0 + T - 1] (Eqs. (5)-(6)):

- e_bar >= theta_success (segment not yet tracked): +dw_inc on every frame;
- e_bar < theta_success and T = T_max (Phi_att): -2 dw_dec on the first floor(T/2) frames, -dw_dec after;
- e_bar < theta_success and T < T_max (Phi_dist): -2 dw_dec before floor(T/3), -dw_dec before floor(T/2),
  0 before floor(2T/3), +dw_inc after: the frames that led to the early end gain weight.

The weights are then clipped to [w_min, w_max] (Algorithm 1: w_t <- max(min(w_t + dw_t, w_max), w_min);
the clipping equation announced in the Method text is missing from the paper's source).

Decisions where the paper leaves a gap:

- Several episodes finished in the same call that cover the same frame: their increments are summed,
  then the sum is clipped once. Algorithm 1 loops over envs and clips after each; the two differ only
  when a bound is hit midway, and summing keeps the update one scatter-add with no order dependence.
- An episode cut by the end of its clip before T_max (a time-out, not a failure): treated like
  T = T_max (Phi_att). The env passes ``reached_tmax = (T == T_max) | clip_end``. Phi_dist exists to
  push weight onto the frames before an early termination, and a clip end is no such event.
- With several clips in one frame index, frames that cannot start an episode (e.g. the last frame
  of each clip) are excluded from p_t by ``valid_start_mask``; the paper has one trajectory.
- Frames where the source stands on something above the floor (the library's ``flat_ground``
  False) are excluded too when the simulation has no boxes (``flat_ground_only``, by default
  whenever terrain is off, :mod:`.terrain`; not in the paper, whose trainer has one flat world):
  such a start would put the robot in the air. With terrain on, every frame can start one.
- Several processes (multi-GPU, :mod:`stubborn.trainer.rl.distributed`): with
  :attr:`AdaptiveSampler.reduce` set, :meth:`~AdaptiveSampler.update` only accumulates its
  increments; :meth:`~AdaptiveSampler.synchronize`, called once per env step by every process,
  sums them over processes and then clips, so every process holds the weights of one sampler that
  saw all episodes. Starts drawn within that step use the weights from before it (a one-step
  delay that a single process does not have).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass
class AdaptiveSamplingCfg:
    """Paper Method, "Probabilistic Termination and Tracking Error Driven Sampling" (paper values)."""

    enabled: bool = True
    """False: uniform start frames and :meth:`AdaptiveSampler.update` is a no-op (ablation)."""
    theta_success: float = 0.06
    """Success threshold on the episode mean keypoint error e_bar, metres."""
    dw_inc: float = 0.10
    """Weight increase step Delta w_i."""
    dw_dec: float = 0.05
    """Weight decrease step Delta w_d (Phi_att / Phi_dist use -2 dw_dec and -dw_dec)."""
    w_min: float = 0.05
    w_max: float = 1.0
    t_max: int = 1000
    """Maximum episode length T_max, steps (only used to validate lengths)."""
    flat_ground_only: bool | None = None
    """Start episodes only on the library's flat-ground frames (False: every frame); None: only
    when the physics has no terrain boxes (``env.terrain``)."""


def valid_starts(
    frames_left: torch.Tensor, flat_ground, cfg: AdaptiveSamplingCfg, terrain: bool = False
) -> torch.Tensor:
    """(N,) bool start frames: not a clip's last frame (frames_left (N,) > 0) and, with
    ``cfg.flat_ground_only`` (None: ``not terrain``), on flat ground (flat_ground (N,) bool,
    array or tensor)."""
    valid = frames_left > 0
    flat_only = cfg.flat_ground_only if cfg.flat_ground_only is not None else not terrain
    if flat_only:
        flat = torch.as_tensor(flat_ground, dtype=torch.bool, device=valid.device)
        if not bool((valid & flat).any()):
            raise ValueError(
                "no frame of the motion library is on flat ground "
                "(frames/flat_ground), so no episode can start; pass "
                "--set env.sampling.flat_ground_only=false to start anywhere"
            )
        valid = valid & flat
    return valid


def keypoint_error(p_tilde_robot: torch.Tensor, p_tilde_ref: torch.Tensor) -> torch.Tensor:
    """Instantaneous keypoint error e_kp (N,) metres: mean over tracked bodies of ||p_robot - p_ref||.

    Both inputs are (N, B, 3) body positions in the yaw-aligned frame of their own root
    (:func:`stubborn.trainer.torch_math.yaw_align`), so global drift and heading do not count.
    The paper does not define e_kp further; the mean per-body Euclidean distance is the MPBPE-style
    choice (paper metrics, root-relative mean per-body position error).
    """
    return torch.linalg.vector_norm(p_tilde_robot - p_tilde_ref, dim=-1).mean(dim=-1)


class EpisodeErrorTracker:
    """Running sum of e_kp per env, giving the episode mean e_bar of paper Eq. (4) at the end.

    Call :meth:`add` once per env step (so the count is the episode length T) and :meth:`finish`
    for the envs whose episode ended, before they are reset.
    """

    def __init__(self, num_envs: int, device: torch.device | str = "cpu"):
        self.sum = torch.zeros(num_envs, device=device)
        self.count = torch.zeros(num_envs, dtype=torch.long, device=device)

    def add(self, e_kp: torch.Tensor) -> None:
        """Accumulate the keypoint error (N,) metres of the current step for all envs."""
        self.sum += e_kp
        self.count += 1

    def finish(self, env_ids: torch.Tensor) -> torch.Tensor:
        """e_bar (len(env_ids),) = (1/T) sum_k e_kp (paper Eq. (4)); resets those envs."""
        mean = self.sum[env_ids] / self.count[env_ids].clamp_min(1)
        self.reset(env_ids)
        return mean

    def reset(self, env_ids: torch.Tensor | None = None) -> None:
        if env_ids is None:
            self.sum.zero_()
            self.count.zero_()
        else:
            self.sum[env_ids] = 0.0
            self.count[env_ids] = 0


class AdaptiveSampler:
    """Start-frame distribution over ``num_frames`` reference frames (Algorithm 1, AdpS block).

    Args:
        num_frames: N, frames of the reference (all clips concatenated in one frame index).
        cfg: paper parameters.
        device: where the weights live (that of the env's tensors).
        valid_start_mask: (N,) bool, frames allowed as t0; default all.
    """

    def __init__(
        self,
        num_frames: int,
        cfg: AdaptiveSamplingCfg | None = None,
        device: torch.device | str = "cpu",
        valid_start_mask: torch.Tensor | None = None,
    ):
        self.cfg = cfg or AdaptiveSamplingCfg()
        self.num_frames = num_frames
        self.device = torch.device(device)
        # Algorithm 1, first line: init w_t <- 1.0 for all t.
        self.weights = torch.ones(num_frames, device=self.device)
        self._cdf: torch.Tensor | None = None  # cumulative p_t, cached between updates
        if valid_start_mask is None:
            valid_start_mask = torch.ones(num_frames, dtype=torch.bool)
        self.valid_start_mask = valid_start_mask.to(self.device, torch.bool)
        if self.valid_start_mask.shape != (num_frames,) or not bool(self.valid_start_mask.any()):
            raise ValueError("valid_start_mask must be (num_frames,) bool with at least one True")
        self.reduce: Callable[[torch.Tensor], torch.Tensor] | None = None
        """Sums a tensor over processes in place (multi-process runs); None: one process."""
        self._pending: torch.Tensor | None = None  # (N,) increments not yet reduced and clipped

    def probabilities(self) -> torch.Tensor:
        """p_t (N,) summing to 1; zero on invalid starts; uniform over valid starts when disabled."""
        p = self._unnormalized()
        return p / p.sum()

    def _unnormalized(self) -> torch.Tensor:
        if self.cfg.enabled:
            # paper Method: p_t = max(w_t, w_min) / sum_j max(w_j, w_min), restricted to valid starts.
            # (Algorithm 1 writes w_t / sum_j w_j: the same once the weights are clipped.)
            return torch.where(self.valid_start_mask, self.weights.clamp_min(self.cfg.w_min), 0.0)
        return self.valid_start_mask.to(self.weights.dtype)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n start frames (n,) long, t0 ~ Cat(p_t) (Algorithm 1), drawn with replacement.

        Inverse-CDF sampling on a cumulative sum cached until the next update: with ~1M library
        frames this is several times cheaper than torch.multinomial, which renormalises every call.
        """
        if self._cdf is None:
            # float64: a float32 running sum over ~1M frames loses the small weights' resolution.
            self._cdf = torch.cumsum(self._unnormalized(), 0, dtype=torch.float64)
        u = (
            torch.rand(n, generator=generator, device=self.device, dtype=torch.float64)
            * self._cdf[-1]
        )
        # right=True: a frame with p_t = 0 has an empty interval and is never chosen.
        return torch.searchsorted(self._cdf, u, right=True).clamp_max(self.num_frames - 1)

    def update(
        self,
        t0: torch.Tensor,
        length: torch.Tensor,
        mean_err: torch.Tensor,
        reached_tmax: torch.Tensor,
    ) -> None:
        """Apply paper Eqs. (5)-(6) for E finished episodes at once, then clip to [w_min, w_max].

        Call it for every episode that ended, by PT termination or by time-out (Algorithm 1:
        "if T >= T_max or tau_k == 1"), before its env is reset.

        Args:
            t0: (E,) long start frames.
            length: (E,) long episode lengths T, 1 <= T <= t_max, with t0 + T <= num_frames.
            mean_err: (E,) mean keypoint error e_bar, metres (paper Eq. (4)).
            reached_tmax: (E,) bool, ``(T == T_max) | clip_end`` (see the module docstring).
        """
        if not self.cfg.enabled or t0.numel() == 0:
            return
        cfg = self.cfg
        t0 = t0.to(self.device, torch.long)
        length = length.to(self.device, torch.long)
        mean_err = mean_err.to(self.device)
        reached_tmax = reached_tmax.to(self.device, torch.bool)
        bad = (length < 1) | (length > cfg.t_max) | (t0 < 0) | (t0 + length > self.num_frames)
        if bool(bad.any()):
            raise ValueError(
                "episodes must satisfy 1 <= T <= t_max and 0 <= t0, t0 + T <= num_frames"
            )

        # Offsets k = t - t0 of every covered frame, (E, K) with K the longest episode.
        k = torch.arange(int(length.max()), device=self.device).unsqueeze(0)
        T = length.unsqueeze(1)
        inside = k < T  # frames [t0, t0 + T - 1]

        # paper Eq. (6), Phi_att: -2 dw_d for t < t0 + floor(T/2), -dw_d otherwise.
        phi_att = torch.where(k < T // 2, -2.0 * cfg.dw_dec, -cfg.dw_dec)
        # paper Eq. (6), Phi_dist: -2 dw_d | -dw_d | 0 | +dw_i at floor(T/3), floor(T/2), floor(2T/3).
        phi_dist = torch.where(
            k < T // 3,
            -2.0 * cfg.dw_dec,
            torch.where(k < T // 2, -cfg.dw_dec, torch.where(k < (2 * T) // 3, 0.0, cfg.dw_inc)),
        )
        # paper Eq. (5): the case is chosen per episode.
        failed = (mean_err >= cfg.theta_success).unsqueeze(1)
        delta = torch.where(
            failed, cfg.dw_inc, torch.where(reached_tmax.unsqueeze(1), phi_att, phi_dist)
        )
        delta = delta * inside

        # Overlapping episodes: increments summed, then clipped once (module docstring). Entries
        # past an episode's end add 0 at index 0, so the whole (E, K) block is one index_add_.
        frames = torch.where(inside, t0.unsqueeze(1) + k, 0)
        if self.reduce is not None:
            if self._pending is None:
                self._pending = torch.zeros_like(self.weights)
            self._pending.index_add_(
                0, frames.reshape(-1), delta.reshape(-1).to(self.weights.dtype)
            )
            return
        self.weights.index_add_(0, frames.reshape(-1), delta.reshape(-1).to(self.weights.dtype))
        # Algorithm 1: w_t <- max(min(w_t + dw_t, w_max), w_min).
        self.weights.clamp_(cfg.w_min, cfg.w_max)
        self._cdf = None

    def synchronize(self) -> None:
        """Multi-process runs: sum every process's pending increments, add them and clip (all
        processes must call this at the same points). A no-op without :attr:`reduce`."""
        if self.reduce is None or not self.cfg.enabled:
            return
        if self._pending is None:
            self._pending = torch.zeros_like(self.weights)
        self.reduce(self._pending)
        self.weights.add_(self._pending).clamp_(self.cfg.w_min, self.cfg.w_max)
        self._pending.zero_()
        self._cdf = None

    def invalidate(self) -> None:
        """Forget cached sampling tables after :attr:`weights` was written from outside."""
        self._cdf = None

    def entropy(self) -> float:
        """Entropy of p_t over the valid starts divided by log(their number): 1 = uniform."""
        p = self.probabilities()[self.valid_start_mask]
        n = p.numel()
        if n == 1:
            return 1.0
        h = -(p * torch.log(p.clamp_min(1e-30))).sum()
        return float(h) / math.log(n)

    def hardest_segments(self, k: int = 10, seg_len: int = 50) -> tuple[torch.Tensor, torch.Tensor]:
        """Top-k windows of ``seg_len`` frames by mean weight (for logging where training focuses).

        The frame index is cut into consecutive windows [i seg_len, (i+1) seg_len), the last one
        possibly shorter. Returns (start frames (k',) long, mean weights (k',)), k' = min(k, windows),
        highest first.
        """
        n_seg = -(-self.num_frames // seg_len)
        padded = torch.full((n_seg * seg_len,), float("nan"), device=self.device)
        padded[: self.num_frames] = self.weights
        means = padded.reshape(n_seg, seg_len).nanmean(dim=1)
        top = torch.topk(means, min(k, n_seg))
        return top.indices * seg_len, top.values

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"weights": self.weights.clone(), "valid_start_mask": self.valid_start_mask.clone()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        weights = state["weights"].to(self.device, self.weights.dtype)
        if weights.shape != self.weights.shape:
            raise ValueError(f"weights shape {tuple(weights.shape)} != ({self.num_frames},)")
        self.weights.copy_(weights)
        self._cdf = None
        self.valid_start_mask.copy_(state["valid_start_mask"].to(self.device, torch.bool))
