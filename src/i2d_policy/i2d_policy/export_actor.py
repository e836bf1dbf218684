"""Export a trained DPA for deployment: the actor's weights and config only, with where they came from.

    python -m i2d_policy.export_actor runs/dpa/ship-s0/checkpoint.pt src/i2d_policy/models/dpa_default.pt

A training checkpoint (``train_dpa``'s ``checkpoint.pt``) also holds the optimizers, every rank's
RNG and environment state: 2-3x the weights, and nothing the ``dpa_policy`` node uses. The export
keeps the actor (``DiffusionPolicyActor.save`` format, read with ``weights_only=True``) and puts in
its ``extra``: the source file's name and SHA-256, the training iteration and env steps, the
training config, and the run's ``eval.json`` when it lies beside the source. ``--eta E`` records
the DDIM eta the actor should drive with (``extra['deploy']['eta']``; ``dpa_policy``, ``drive``
and ``evaluate`` use it unless told otherwise): which read-out drives best has to be measured per
actor (docs/dpa_training.md). The file is written atomically (temp file, then rename).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

from i2d_common.graceful_stop import entry_point

from .dpa import DiffusionPolicyActor

PROVENANCE_KEYS = ('iteration', 'env_steps', 'train_config', 'eval_ref', 'world_size')
"""Keys of a training checkpoint's ``extra`` that the export keeps (the rest is resume state)."""


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            h.update(block)
    return h.hexdigest()


def export_actor(source: Path, dest: Path, note: str = '', eta: float | None = None) -> dict:
    """Write the actor of ``source`` to ``dest``; returns the ``extra`` written. ``eta``: the DDIM
    eta to drive with (kept as ``extra['deploy']['eta']``), None to name none (then 0 is used)."""
    if eta is not None and not 0.0 <= float(eta) <= 1.0:
        raise ValueError(f'eta must be in [0, 1], got {eta}')
    source, dest = Path(source), Path(dest)
    payload = DiffusionPolicyActor.read_checkpoint(source)
    actor = DiffusionPolicyActor.from_checkpoint(source)  # validates config and weights
    old = payload.get('extra', {}) or {}
    extra = {k: old[k] for k in PROVENANCE_KEYS if k in old}
    extra['source'] = {'file': source.name, 'sha256': sha256(source)}
    eval_json = source.parent / 'eval.json'
    if eval_json.is_file():
        try:
            extra['eval'] = json.loads(eval_json.read_text())
        except ValueError as exc:
            raise ValueError(f'{eval_json} is not valid JSON: {exc}') from exc
    if note:
        extra['note'] = note
    if eta is not None:
        extra['deploy'] = {'eta': float(eta)}
    actor.save(dest, extra=extra)
    return extra


@entry_point('export_actor')
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('source', type=Path, help="train_dpa's checkpoint.pt (or any DPA checkpoint)")
    ap.add_argument('dest', type=Path, help='where to write the actor-only checkpoint')
    ap.add_argument('--note', default='', help='free text kept in the checkpoint (how it was trained)')
    ap.add_argument('--eta', type=float, default=None,
                    help='the DDIM eta this actor drives with by default (0 = deterministic DDIM, 1 = the '
                         'stochastic policy PPO trained); omitted: none recorded, users get 0')
    args = ap.parse_args(argv)
    try:
        extra = export_actor(args.source, args.dest, args.note, args.eta)
    except (FileNotFoundError, ValueError) as exc:
        print(f'export_actor: {exc}', file=sys.stderr)
        return 1
    size = args.dest.stat().st_size
    print(f'export_actor: wrote {args.dest} ({size / 1e6:.2f} MB; from {args.source}, '
          f'iteration {extra.get("iteration", "?")}, {extra.get("env_steps", "?")} env steps)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
