"""The paper's action space, and every conversion between its representations (ROS-free core).

Imagine-2-Drive ("Action Space", "Horizon and Context Length"): an action is one step of the
waypoint trajectory in the ego's local frame, ``a = (dX, dY)``, with ``dX`` fixed at 1 m and ``dY``
discretised into 11 equal bins over (-0.5, 0.5) m, each encoded as a one-hot of size 11. A plan
is ``H = 9`` such steps.

Frames follow ROS: ``base_link`` x forward, y LEFT, so ``dY > 0`` (bins above the middle one)
moves the car to the left. With the defaults the bin centres are ``-0.5 + (k + 0.5) / 11``:
bin 0 is -0.4545 m (right), bin 5 is 0.0, bin 10 is +0.4545 m (left).

Representations handled here, all with the horizon on the second-to-last (one-hot, waypoints) or
last (bins, dY) axis:

- bins      ``(..., H)`` int
- dY        ``(..., H)`` float, metres per 1 m step
- one-hot   ``(..., H, n_bins)`` float32 (the diffusion policy's space)
- waypoints ``(..., H, 2)`` float, ``x = dX * (1..H)``, ``y = cumsum(dY)``, in the planning frame
- ``nav_msgs/Path`` (only in :func:`waypoints_to_path` / :func:`path_to_waypoints`, which import
  the message packages lazily so this module imports without ROS)

The element-wise conversions (bins <-> dY <-> one-hot) accept any leading shape and also torch
tensors, returning the same type (torch in, torch out, same device); numpy is the main path.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from i2d_common.geometry import yaw_to_quaternion

__all__ = [
    'ActionSpace',
    'DEFAULT_ACTION_SPACE',
    'waypoints_to_path',
    'path_to_waypoints',
]


def _is_torch(x: Any) -> bool:
    """True if ``x`` is a torch tensor, without importing torch when nobody else has."""
    torch = sys.modules.get('torch')
    return torch is not None and isinstance(x, torch.Tensor)


@dataclass(frozen=True)
class ActionSpace:
    """The discretised lateral action space: ``H`` steps of ``dX`` ahead, ``dY`` in ``n_bins`` bins."""

    horizon: int = 9
    """Steps per plan (the paper's prediction horizon H)."""
    n_bins: int = 11
    """Number of equal dY bins (one-hot size)."""
    dx: float = 1.0
    """Longitudinal advance per step, metres (fixed, the paper's dX)."""
    dy_low: float = -0.5
    """Lower edge of the dY range, metres (right, since y is left)."""
    dy_high: float = 0.5
    """Upper edge of the dY range, metres (left)."""

    def __post_init__(self) -> None:
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f'horizon must be a positive integer, got {self.horizon!r}')
        if int(self.n_bins) != self.n_bins or self.n_bins < 1:
            raise ValueError(f'n_bins must be a positive integer, got {self.n_bins!r}')
        if not (math.isfinite(self.dx) and self.dx > 0.0):
            raise ValueError(f'dx must be finite and > 0, got {self.dx!r}')
        if not (math.isfinite(self.dy_low) and math.isfinite(self.dy_high)
                and self.dy_low < self.dy_high):
            raise ValueError(
                f'need finite dy_low < dy_high, got ({self.dy_low!r}, {self.dy_high!r})')

    # ------------------------------------------------------------------ bins
    @property
    def bin_width(self) -> float:
        """Width of one dY bin, metres."""
        return (self.dy_high - self.dy_low) / self.n_bins

    @property
    def bin_centres(self) -> np.ndarray:
        """``(n_bins,)`` float64 dY of each bin's centre, metres (ascending: right to left)."""
        k = np.arange(self.n_bins, dtype=np.float64)
        return self.dy_low + (self.dy_high - self.dy_low) * (k + 0.5) / self.n_bins

    @property
    def max_abs_dy(self) -> float:
        """Largest |dY| a bin can express, metres (0.4545 with the defaults)."""
        return float(np.max(np.abs(self.bin_centres)))

    @property
    def zero_bin(self) -> int:
        """Index of the bin nearest to dY = 0 (5 with the defaults): 'straight ahead'."""
        return int(np.argmin(np.abs(self.bin_centres)))

    @property
    def step_x(self) -> np.ndarray:
        """``(H,)`` x of each waypoint in the planning frame: ``dx * (1..H)``."""
        return self.dx * np.arange(1, self.horizon + 1, dtype=np.float64)

    def _check_bins_numpy(self, bins: Any) -> np.ndarray:
        arr = np.asarray(bins)
        if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer)
                                         or np.issubdtype(arr.dtype, np.floating)):
            raise ValueError(f'bins must be integers, got dtype {arr.dtype}')
        if np.issubdtype(arr.dtype, np.floating):
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise ValueError('bins must be integers, got non-integral values')
            arr = arr.astype(np.int64)
        if arr.size and (arr.min() < 0 or arr.max() >= self.n_bins):
            raise ValueError(
                f'bins out of range [0, {self.n_bins - 1}]: min {arr.min()}, max {arr.max()}')
        return arr.astype(np.int64, copy=False)

    def _check_bins_torch(self, bins: Any) -> Any:
        import torch
        if bins.dtype == torch.bool:
            raise ValueError('bins must be integers, got dtype torch.bool')
        if bins.is_floating_point():
            if not bool(torch.all(torch.isfinite(bins))) or bool(torch.any(bins != bins.round())):
                raise ValueError('bins must be integers, got non-integral values')
        bins = bins.long()
        if bins.numel() and (int(bins.min()) < 0 or int(bins.max()) >= self.n_bins):
            raise ValueError(
                f'bins out of range [0, {self.n_bins - 1}]: '
                f'min {int(bins.min())}, max {int(bins.max())}')
        return bins

    def bins_to_dy(self, bins: Any) -> Any:
        """``(..., H)`` int bins -> ``(..., H)`` float dY, metres (bin centres).

        Raises ValueError on non-integer or out-of-range bins. Torch in -> float32 torch out.
        """
        if _is_torch(bins):
            import torch
            b = self._check_bins_torch(bins)
            centres = torch.as_tensor(self.bin_centres, dtype=torch.float32, device=b.device)
            return centres[b]
        return self.bin_centres[self._check_bins_numpy(bins)]

    def dy_to_bins(self, dy: Any) -> Any:
        """``(..., H)`` float dY -> ``(..., H)`` int64 bins of the nearest centre.

        Values outside (dy_low, dy_high) go to the end bins. Raises ValueError on NaN.
        Torch in -> int64 torch out.
        """
        if _is_torch(dy):
            import torch
            if bool(torch.any(torch.isnan(dy))):
                raise ValueError('dy contains NaN')
            k = torch.floor((dy.double() - self.dy_low) / self.bin_width)
            return k.clamp(0, self.n_bins - 1).long()
        arr = np.asarray(dy, dtype=np.float64)
        if np.any(np.isnan(arr)):
            raise ValueError('dy contains NaN')
        # Equal bins: the bin that contains dy is the one whose centre is nearest.
        k = np.floor((arr - self.dy_low) / self.bin_width)
        return np.clip(k, 0, self.n_bins - 1).astype(np.int64)

    # --------------------------------------------------------------- one-hot
    def bins_to_onehot(self, bins: Any) -> Any:
        """``(..., H)`` int bins -> ``(..., H, n_bins)`` float32 one-hot (numpy or torch)."""
        if _is_torch(bins):
            import torch
            b = self._check_bins_torch(bins)
            return torch.nn.functional.one_hot(b, self.n_bins).to(torch.float32)
        b = self._check_bins_numpy(bins)
        return np.eye(self.n_bins, dtype=np.float32)[b]

    def onehot_to_bins(self, x: Any) -> Any:
        """``(..., H, n_bins)`` (soft / noisy) one-hot -> ``(..., H)`` int64 bins by argmax.

        Works on denoised diffusion samples that are not exactly one-hot. Raises ValueError if the
        last axis is not ``n_bins`` or the input has NaN. Numpy or torch (same type out).
        """
        if _is_torch(x):
            import torch
            if x.ndim < 1 or x.shape[-1] != self.n_bins:
                raise ValueError(f'last axis must be n_bins={self.n_bins}, got shape {tuple(x.shape)}')
            if x.is_floating_point() and bool(torch.any(torch.isnan(x))):
                raise ValueError('one-hot contains NaN')
            return x.argmax(dim=-1)
        arr = np.asarray(x)
        if arr.ndim < 1 or arr.shape[-1] != self.n_bins:
            raise ValueError(f'last axis must be n_bins={self.n_bins}, got shape {arr.shape}')
        if np.issubdtype(arr.dtype, np.floating) and np.any(np.isnan(arr)):
            raise ValueError('one-hot contains NaN')
        return np.argmax(arr, axis=-1).astype(np.int64)

    # ------------------------------------------------------------- waypoints
    def dy_to_waypoints(self, dy: Any) -> np.ndarray:
        """``(..., H)`` dY -> ``(..., H, 2)`` waypoints ``x = dx*(1..H)``, ``y = cumsum(dY)``.

        The waypoints are in the planning frame (base_link when the plan was made); the car itself
        is the implicit start (0, 0). Raises ValueError if the last axis is not H or dY is not
        finite.
        """
        arr = np.asarray(dy, dtype=np.float64)
        if arr.ndim < 1 or arr.shape[-1] != self.horizon:
            raise ValueError(f'last axis must be horizon={self.horizon}, got shape {arr.shape}')
        if not np.all(np.isfinite(arr)):
            raise ValueError('dy contains NaN or inf')
        y = np.cumsum(arr, axis=-1)
        x = np.broadcast_to(self.step_x, y.shape)
        return np.stack([x, y], axis=-1)

    def waypoints_to_dy(self, wp: Any, x_tol: float = 1e-3) -> np.ndarray:
        """``(..., H, 2)`` waypoints -> ``(..., H)`` dY (differences of y, starting from 0).

        Raises ValueError if the shape is not ``(..., H, 2)``, values are not finite, or the x of
        the waypoints is not ``dx*(1..H)`` within ``x_tol`` metres.
        """
        arr = np.asarray(wp, dtype=np.float64)
        if arr.ndim < 2 or arr.shape[-2:] != (self.horizon, 2):
            raise ValueError(
                f'waypoints must have shape (..., {self.horizon}, 2), got {arr.shape}')
        if not np.all(np.isfinite(arr)):
            raise ValueError('waypoints contain NaN or inf')
        x_err = np.abs(arr[..., 0] - self.step_x)
        if np.any(x_err > x_tol):
            raise ValueError(
                f'waypoint x must be dx*(1..{self.horizon}) with dx={self.dx} '
                f'(max deviation {float(x_err.max()):.4g} m > tolerance {x_tol} m)')
        y = arr[..., 1]
        return np.diff(y, axis=-1, prepend=np.zeros_like(y[..., :1]))

    def bins_to_waypoints(self, bins: Any) -> np.ndarray:
        """``(..., H)`` bins -> ``(..., H, 2)`` waypoints (numpy)."""
        if _is_torch(bins):
            bins = bins.detach().cpu().numpy()
        return self.dy_to_waypoints(self.bins_to_dy(bins))

    def waypoints_to_bins(self, wp: Any, x_tol: float = 1e-3) -> np.ndarray:
        """``(..., H, 2)`` waypoints -> ``(..., H)`` bins (nearest; per-step dY out of range clipped)."""
        return self.dy_to_bins(self.waypoints_to_dy(wp, x_tol=x_tol))


DEFAULT_ACTION_SPACE = ActionSpace()
"""The paper's action space: H = 9, 11 bins over (-0.5, 0.5) m, dX = 1 m."""


# ------------------------------------------------------------------- nav_msgs
def waypoints_to_path(waypoints: Any, header: Any) -> Any:
    """``(N, 2)`` waypoints in the planning frame -> ``nav_msgs/Path``.

    ``header`` (std_msgs/Header) is copied into the Path and into every pose: forward the camera
    frame's stamp, and a frame_id that names the planning frame (base_link). Each pose's
    orientation is the yaw of the segment from the previous waypoint (the car, (0, 0), for the
    first one) towards it. Raises ValueError on a wrong shape or non-finite values.
    """
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path
    from std_msgs.msg import Header

    wp = np.asarray(waypoints, dtype=np.float64)
    if wp.ndim != 2 or wp.shape[1] != 2:
        raise ValueError(f'waypoints must have shape (N, 2), got {wp.shape}')
    if not np.all(np.isfinite(wp)):
        raise ValueError('waypoints contain NaN or inf')

    def _copy_header() -> Header:
        return Header(stamp=header.stamp, frame_id=header.frame_id)

    path = Path(header=_copy_header())
    prev = np.zeros(2)
    prev_yaw = 0.0
    for p in wp:
        d = p - prev
        # A zero-length segment has no direction: keep the previous one.
        yaw = math.atan2(d[1], d[0]) if np.hypot(d[0], d[1]) > 1e-9 else prev_yaw
        ps = PoseStamped(header=_copy_header())
        ps.pose.position.x = float(p[0])
        ps.pose.position.y = float(p[1])
        ps.pose.position.z = 0.0
        qx, qy, qz, qw = yaw_to_quaternion(yaw)
        ps.pose.orientation.x = qx
        ps.pose.orientation.y = qy
        ps.pose.orientation.z = qz
        ps.pose.orientation.w = qw
        path.poses.append(ps)
        prev, prev_yaw = p, yaw
    return path


def path_to_waypoints(path: Any, max_poses: int = 50,
                      expected_frame: str | None = None) -> np.ndarray:
    """``nav_msgs/Path`` -> ``(N, 2)`` float64 array of the poses' (x, y), in the Path's frame.

    Raises ValueError naming the problem: no poses, more than ``max_poses`` poses, a NaN / inf
    position, or (if ``expected_frame`` is given) a header.frame_id other than that.
    """
    if expected_frame is not None and path.header.frame_id != expected_frame:
        raise ValueError(
            f"path frame_id '{path.header.frame_id}' is not the expected '{expected_frame}'")
    n = len(path.poses)
    if n == 0:
        raise ValueError('path is empty (no poses)')
    if n > max_poses:
        raise ValueError(f'path has {n} poses, more than the limit max_poses={max_poses}')
    wp = np.array([(ps.pose.position.x, ps.pose.position.y) for ps in path.poses],
                  dtype=np.float64)
    bad = ~np.all(np.isfinite(wp), axis=1)
    if np.any(bad):
        raise ValueError(f'path pose {int(np.argmax(bad))} has a NaN or inf position')
    return wp
