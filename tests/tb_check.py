"""A trainer's TensorBoard events read back with tensorboard's own reader (EventAccumulator)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass
class TBEvents:
    files: list[Path]
    """The event files in the folder."""
    scalars: dict[str, list[tuple[int, float]]]
    """tag -> (step, value) of every scalar event."""
    images: dict[str, list[tuple[int, int, int]]]
    """tag -> (step, width, height) of every image event."""


def read_tb(folder: str | Path) -> TBEvents:
    """Every scalar and image of the event files in ``folder`` (a run's tb/), all events kept."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folder = Path(folder)
    files = sorted(folder.glob('events.out.tfevents.*')) if folder.is_dir() else []
    if not files:
        return TBEvents([], {}, {})
    acc = EventAccumulator(str(folder), size_guidance={'scalars': 0, 'images': 0})
    acc.Reload()
    tags = acc.Tags()
    return TBEvents(files,
                    {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in tags.get('scalars', [])},
                    {t: [(e.step, e.width, e.height) for e in acc.Images(t)] for t in tags.get('images', [])})
