"""TensorBoard events for the trainers: one writer per run folder (``<run>/tb``), on by default.

Every trainer (``train_dpa``, ``train_world_model``, ``train_sb3``, ``train_i2d``) opens its writer
with :func:`open_writer` before its long work starts, so a missing ``tensorboard`` package is a
clear error at once rather than a run without events; each has a flag to turn them off. Writing
events draws no random numbers and changes nothing the training computes (a resumed run stays
exact with or without them). ``tensorboard --logdir runs/`` shows every run below ``runs/``.

``torch.utils.tensorboard`` is imported when a writer is opened, so ``i2d_common`` itself needs
neither torch nor tensorboard.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

TB_DIR = 'tb'
"""The events' folder inside a run folder."""


def open_writer(run_dir: str | Path, enabled: bool = True, off_flag: str = '--no-tensorboard',
                error: type[BaseException] = SystemExit, who: str = '', fresh: bool = False,
                purge_step: int | None = None):
    """A ``SummaryWriter`` on ``<run_dir>/tb``, or None when ``enabled`` is false.

    TensorBoard asked for (the default) but not importable raises ``error`` (the caller's set-up
    error class) naming the package and ``off_flag``, the caller's way to turn events off.
    ``fresh``: a run that starts anew in this folder (its CSV log starts anew too): the event files
    of an earlier run there are removed first, so that TensorBoard does not mix the two. A resumed
    run adds a file beside its earlier ones (TensorBoard reads them as one run).
    ``purge_step``: a resumed run's first step after its checkpoint: the new file starts with a
    SessionLog.START at that step, so TensorBoard drops the events of the earlier files at or after
    it (those a killed run wrote after its last checkpoint, written again by the resumed run)."""
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        prefix = f'{who}: ' if who else ''
        raise error(f'{prefix}TensorBoard events are written by default, but tensorboard does not import '
                    f'({exc}): install it (requirements.txt pins it) or turn the events off with {off_flag}') from exc
    folder = Path(run_dir) / TB_DIR
    if fresh:
        for old in folder.glob('events.out.tfevents.*'):
            old.unlink(missing_ok=True)
    writer = SummaryWriter(str(folder))
    if purge_step is not None:
        purge_from(writer, purge_step)
    return writer


def purge_from(writer, step: int) -> None:
    """Make TensorBoard drop the events of the folder's earlier files at ``step`` and after (a
    SessionLog.START at ``step``, as ``SummaryWriter(purge_step=...)`` writes): a resumed run calls it
    with its first step after the checkpoint, before it logs anything."""
    if writer is None:
        return
    from tensorboard.compat.proto.event_pb2 import Event, SessionLog

    writer._get_file_writer().add_event(Event(step=int(step), session_log=SessionLog(status=SessionLog.START)))
    writer.flush()


def add_scalars(writer, values: Mapping[str, Any], step: int, prefix: str = '', skip: Iterable[str] = ()) -> None:
    """Every finite number of ``values`` as the scalar ``prefix + key`` at ``step`` (text, empty
    cells, NaN and booleans are left out), then flush (a long run's events reach the disk as it goes)."""
    if writer is None:
        return
    skip = set(skip)
    for key, value in values.items():
        if key in skip or isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            continue
        if math.isfinite(float(value)):
            writer.add_scalar(prefix + key, float(value), int(step))
    writer.flush()


def add_image(writer, tag: str, image: np.ndarray, step: int) -> None:
    """An (h, w, 3) uint8 picture as the image ``tag`` at ``step``, then flush."""
    if writer is None:
        return
    writer.add_image(tag, np.ascontiguousarray(image, dtype=np.uint8), int(step), dataformats='HWC')
    writer.flush()
