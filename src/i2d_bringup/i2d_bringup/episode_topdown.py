"""``drive``'s top-down picture per episode, ``<run-dir>/episode-<n>-topdown.png``: the road, its
lanes, the traffic at a few instants, the ego's path coloured by time and where and why the
episode ended, drawn by :func:`i2d_sim_bridge.topdown.draw_topdown` as ``evaluate --pictures``
draws its own (through :class:`~i2d_sim_bridge.topdown.EpisodeTrace`).

ROS-free: ``drive``'s node (:class:`~i2d_bringup.drive_client.DriveClient`) converts the messages
and feeds :class:`TopdownRecorder` plain values: the ego's pose from ``odom`` on every tick and
the other cars from ``sim/traffic`` (poses in ``base_link``, on policy steps), each with its
tick's stamp. The recorder pairs a traffic message with the pose of the same stamp (whichever
arrives first), takes both into the map frame, and keeps per episode the path with its times
(simulation seconds since the episode's first pose) and the traffic at one instant per
``snapshot_period`` s, at most ``max_snapshots`` of them (past that, every other one is dropped
and the period doubled: memory stays bounded on any route), plus the newest one, the episode's
last instant with traffic. :meth:`TopdownRecorder.finish` hands the episode over as an
``EpisodeTrace`` with the episode result's end reason and metrics.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import numpy as np

from i2d_sim_bridge.topdown import EpisodeTrace, RoadLines, TrafficSnapshot

CAR_SIZE = (5.0, 2.0)
"""(length, width) of the ego and of every other car (m): highway-env's Vehicle, which every car
of the simulator is; ``sim/traffic`` carries poses only."""
SNAPSHOT_PERIOD = 1.0
"""Simulation seconds between the traffic instants kept (the bridge sends traffic every 0.5 s)."""
MAX_SNAPSHOTS = 120
"""Traffic instants kept per episode at most (the picture draws 3 per panel, 6 panels at most)."""
_POSES_BY_STAMP = 64
"""Recent poses kept by stamp to pair a traffic message with (it arrives within its tick)."""
_PENDING = 8
"""Traffic messages kept until the pose of their stamp arrives."""


class TopdownRecorder:
    """The episode being driven, for its top-down picture (module docstring).

    ``start(scenario, **meta)`` before each episode's reset; ``on_odom`` / ``on_traffic`` with
    every message; ``finish(result, road)`` -> the EpisodeTrace to draw (``trace.draw(path)``).
    """

    def __init__(self, snapshot_period: float = SNAPSHOT_PERIOD, max_snapshots: int = MAX_SNAPSHOTS,
                 car_size: tuple[float, float] = CAR_SIZE) -> None:
        if snapshot_period <= 0 or max_snapshots < 2:
            raise ValueError(f'need snapshot_period > 0 and max_snapshots >= 2, got {snapshot_period}, '
                             f'{max_snapshots}')
        self.snapshot_period = float(snapshot_period)
        self.max_snapshots = int(max_snapshots)
        self.car_size = (float(car_size[0]), float(car_size[1]))
        self.trace: EpisodeTrace | None = None
        self.received = 0
        """Traffic messages received this episode."""
        self.last_stamp: int | None = None
        """Stamp of the newest pose this episode [ns]."""
        self._period = self.snapshot_period
        self._t0: int | None = None
        self._poses: OrderedDict[int, tuple[float, float, float]] = OrderedDict()
        self._pending: OrderedDict[int, np.ndarray] = OrderedDict()
        self._latest: TrafficSnapshot | None = None

    def start(self, scenario: str, **meta: Any) -> None:
        """A new episode (its road comes with :meth:`finish`); ``meta`` goes into the title."""
        self.trace = EpisodeTrace(RoadLines(), scenario, self.car_size, **meta)
        self.received = 0
        self.last_stamp = None
        self._period = self.snapshot_period
        self._t0 = None
        self._poses.clear()
        self._pending.clear()
        self._latest = None

    def on_odom(self, stamp_ns: int, x: float, y: float, yaw: float) -> None:
        """The ego's map pose of the tick stamped ``stamp_ns``."""
        if self.trace is None:
            return
        if self._t0 is None:
            self._t0 = int(stamp_ns)
        self.last_stamp = int(stamp_ns)
        pose = (float(x), float(y), float(yaw))
        self.trace.t.append((int(stamp_ns) - self._t0) * 1e-9)
        self.trace.pose.append(pose)
        self._poses[int(stamp_ns)] = pose
        while len(self._poses) > _POSES_BY_STAMP:
            self._poses.popitem(last=False)
        rel = self._pending.pop(int(stamp_ns), None)
        if rel is not None:
            self._snapshot(int(stamp_ns), rel, pose)

    def on_traffic(self, stamp_ns: int, rel: np.ndarray) -> None:
        """The other cars of the tick stamped ``stamp_ns``: (M, 3) x, y, yaw in base_link."""
        if self.trace is None:
            return
        self.received += 1
        rel = np.asarray(rel, dtype=np.float64).reshape(-1, 3)
        pose = self._poses.get(int(stamp_ns))
        if pose is None:   # its odom is still in flight
            self._pending[int(stamp_ns)] = rel
            while len(self._pending) > _PENDING:
                self._pending.popitem(last=False)
            return
        self._snapshot(int(stamp_ns), rel, pose)

    def _snapshot(self, stamp_ns: int, rel: np.ndarray, pose: tuple[float, float, float]) -> None:
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        boxes = np.empty((len(rel), 5), dtype=np.float64)
        boxes[:, 0] = x + c * rel[:, 0] - s * rel[:, 1]
        boxes[:, 1] = y + s * rel[:, 0] + c * rel[:, 1]
        boxes[:, 2] = rel[:, 2] + yaw
        boxes[:, 3:] = self.car_size
        snap = TrafficSnapshot((stamp_ns - self._t0) * 1e-9, boxes, np.array([x, y, yaw, *self.car_size]))
        self._latest = snap
        kept = self.trace.snapshots
        if kept and snap.t - kept[-1].t < self._period - 1e-6:
            return
        kept.append(snap)
        if len(kept) > self.max_snapshots:   # thin out: every other instant, twice the period
            kept[:] = kept[::2]
            self._period *= 2.0

    @property
    def snapshots(self) -> list[TrafficSnapshot]:
        """The traffic instants kept so far this episode, the newest one included."""
        return [] if self.trace is None else self._with_latest(self.trace.snapshots)

    def _with_latest(self, kept: list[TrafficSnapshot]) -> list[TrafficSnapshot]:
        if self._latest is not None and (not kept or kept[-1] is not self._latest):
            return [*kept, self._latest]
        return list(kept)

    def finish(self, result: Any, road: RoadLines) -> EpisodeTrace | None:
        """The episode as an EpisodeTrace on ``road``, ended as ``result`` says (an EpisodeResult:
        end reason, route completion, return, infractions); None if no pose arrived. The recorder
        then waits for the next :meth:`start`."""
        trace, self.trace = self.trace, None
        if trace is None or not trace.pose:
            return None
        trace.snapshots = self._with_latest(trace.snapshots)
        trace.road = road
        trace.finish(result)
        return trace
