"""``sample_efficiency``: evaluation SR / RC / return against online policy steps, for Imagine-2-Drive
runs and model-free baselines on the same evaluation starts (the claim of the paper: docs/results.md).

    python -m i2d_bringup.sample_efficiency \\
        --i2d runs/i2d-cpu-latent-s0:prior=3814 \\
        --eval 'DPA model-free s0=10240:runs/eval/v2-kl01-10k' 'DPA model-free s0=20480:runs/eval/v2-kl01-20k' \\
        --sb3 runs/sb3/ppo10-s0 --out docs/img/results/sample_efficiency.png --table runs/results/table.md

Sources (all on the yardstick's evaluation starts, ``i2d_policy.evaluate``):

- ``--i2d RUN[:prior=N][:label=NAME]``: a ``train_i2d`` run folder; its ``curve.csv`` rows that were
  evaluated. ``prior`` adds N online steps to every row: the recorded steps behind a world model the
  run started from (``world_model.init_from``), which are online experience too.
- ``--eval 'LABEL=STEPS:DIR[#PLANNER]'``: one ``evaluate`` output folder (its ``table.csv``; PLANNER names
  the row where it holds several) of a
  policy trained with STEPS online steps; rows with the same LABEL form one curve.
- ``--sb3 RUN[:label=NAME]``: an ``sb3_baselines`` run folder; its budget evaluations (``curve.csv``,
  one row per scenario, averaged over the scenarios as the yardstick pools them).

Writes the picture (SR, RC and return against online steps, one line per curve) and a Markdown
table (one row per point), both atomically. Curves are compared at the online steps they share:
nothing is interpolated.
"""
from __future__ import annotations

import argparse
import csv
import io
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

from i2d_common.atomic import atomic_write

METRICS = ('success_rate', 'route_completion', 'infractions_per_km', 'return_mean')


class SourceError(ValueError):
    """A source that cannot be read: says which and why."""


@dataclass
class Point:
    online_steps: int
    success_rate: float
    route_completion: float
    infractions_per_km: float
    return_mean: float
    episodes: int
    note: str = ''


@dataclass
class Curve:
    label: str
    kind: str   # 'imagination' or 'model-free'
    points: list[Point] = field(default_factory=list)


def _options(spec: str) -> tuple[str, dict[str, str]]:
    head, *rest = spec.split(':')
    opts = {}
    for part in rest:
        if '=' not in part:
            raise SourceError(f'{spec!r}: option {part!r} is not key=value')
        k, v = part.split('=', 1)
        opts[k] = v
    return head, opts


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        raise SourceError(f'{path} not found')
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def _num(row: dict[str, str], key: str, where: Path) -> float:
    try:
        return float(row[key])
    except (KeyError, TypeError, ValueError) as exc:
        raise SourceError(f'{where}: column {key!r} missing or not a number in {row}') from exc


def read_i2d(spec: str) -> Curve:
    """The evaluated rows of a train_i2d run's curve.csv."""
    folder, opts = _options(spec)
    unknown = set(opts) - {'prior', 'label'}
    if unknown:
        raise SourceError(f'--i2d {spec!r}: unknown options {sorted(unknown)} (prior, label)')
    prior = int(opts.get('prior', 0))
    path = Path(folder) / 'curve.csv'
    curve = Curve(opts.get('label', f'Imagine-2-Drive ({Path(folder).name})'), 'imagination')
    for r in _rows(path):
        if r.get('route_completion', '') == '':
            continue
        curve.points.append(Point(int(r['online_steps']) + prior, *(_num(r, k, path) for k in METRICS),
                                  episodes=int(float(r.get('episodes') or 0)),
                                  note=f'{int(float(r.get("imagined_steps") or 0))} imagined steps in its last stage'))
    if not curve.points:
        raise SourceError(f'{path}: no evaluated iteration yet')
    return curve


def read_eval(spec: str, curves: dict[str, Curve]) -> None:
    """'LABEL=STEPS:DIR[#PLANNER]': one evaluate folder's planner row (the only one, or PLANNER's),
    added to LABEL's curve."""
    if '=' not in spec or ':' not in spec.split('=', 1)[1]:
        raise SourceError(f"--eval {spec!r}: expected 'LABEL=STEPS:DIR[#PLANNER]'")
    label, rest = spec.split('=', 1)
    steps, folder = rest.split(':', 1)
    folder, _, planner = folder.partition('#')
    path = Path(folder) / 'table.csv'
    rows = _rows(path)
    if planner:
        rows = [r for r in rows if r.get('planner') == planner]
        if len(rows) != 1:
            raise SourceError(f'{path}: no planner {planner!r} (or more than one)')
    elif len(rows) != 1:
        raise SourceError(f'{path}: {len(rows)} planners; name one: DIR#PLANNER')
    r = rows[0]
    curve = curves.setdefault(label, Curve(label, 'model-free'))
    curve.points.append(Point(int(steps), *(_num(r, k, path) for k in METRICS), episodes=int(r['episodes'])))


def read_sb3(spec: str) -> Curve:
    """An SB3 run's budget evaluations: its pooled row ('all') where there is one, else its scenario
    rows pooled (each weighted by its episodes)."""
    folder, opts = _options(spec)
    path = Path(folder) / 'curve.csv'
    by_steps: dict[int, list[dict[str, str]]] = {}
    for r in _rows(path):
        by_steps.setdefault(int(r['online_steps']), []).append(r)
    curve = Curve(opts.get('label', f'SB3 ({Path(folder).name})'), 'model-free')
    for steps, rows in sorted(by_steps.items()):
        pooled_row = [r for r in rows if r.get('scenario') == 'all']   # the run's own pooled row, where it wrote one
        if pooled_row:
            r = pooled_row[-1]
            curve.points.append(Point(steps, *(_num(r, k, path) for k in METRICS), episodes=int(r['episodes']),
                                      note='pooled by the run'))
            continue
        n = [int(r['episodes']) for r in rows]
        total = sum(n)
        pooled = [sum(_num(r, k, path) * e for r, e in zip(rows, n)) / total for k in METRICS]
        curve.points.append(Point(steps, *pooled, episodes=total, note=f'{len(rows)} scenarios'))
    if not curve.points:
        raise SourceError(f'{path}: no budget evaluation')
    return curve


def table(curves: list[Curve]) -> str:
    lines = ['| run | online steps | SR % | RC % | infractions/km | return | episodes |',
             '|---|---|---|---|---|---|---|']
    for c in curves:
        for p in sorted(c.points, key=lambda p: p.online_steps):
            lines.append(f'| {c.label} | {p.online_steps} | {p.success_rate:.1f} | {p.route_completion:.1f} | '
                         f'{p.infractions_per_km:.1f} | {p.return_mean:.0f} | {p.episodes} |')
    return '\n'.join(lines) + '\n'


def plot(curves: list[Curve], path: Path, title: str = '') -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, key, label in zip(axes, ('success_rate', 'route_completion', 'return_mean'),
                              ('success rate %', 'route completion %', 'episodic return')):
        for c in curves:
            pts = sorted(c.points, key=lambda p: p.online_steps)
            style = 'o-' if c.kind == 'imagination' else 's--'
            ax.plot([p.online_steps for p in pts], [getattr(p, key) for p in pts], style, ms=4, label=c.label,
                    lw=2.0 if c.kind == 'imagination' else 1.2)
        ax.set_xlabel('online policy steps')
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: fig.savefig(f, dpi=90, format='png'))
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='sample_efficiency', description=__doc__.split('\n\n')[0])
    ap.add_argument('--i2d', nargs='*', default=[], metavar='RUN[:prior=N][:label=NAME]')
    ap.add_argument('--eval', nargs='*', default=[], metavar='LABEL=STEPS:DIR[#PLANNER]')
    ap.add_argument('--sb3', nargs='*', default=[], metavar='RUN[:label=NAME]')
    ap.add_argument('--out', required=True, help='the picture (.png)')
    ap.add_argument('--table', default=None, help='the Markdown table (default: next to --out, .md)')
    ap.add_argument('--title', default='evaluation starts (the yardstick) against online policy steps')
    args = ap.parse_args(argv)
    try:
        curves = [read_i2d(s) for s in args.i2d]
        evals: dict[str, Curve] = {}
        for s in args.eval:
            read_eval(s, evals)
        curves += list(evals.values()) + [read_sb3(s) for s in args.sb3]
    except (SourceError, OSError) as exc:
        print(f'sample_efficiency: {exc}', file=sys.stderr)
        return 2
    if not curves:
        ap.error('give at least one of --i2d, --eval, --sb3')
    out = Path(args.out)
    plot(curves, out, args.title)
    md = table(curves)
    table_path = Path(args.table) if args.table else out.with_suffix('.md')
    table_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(table_path, lambda f: f.write(md.encode()))
    sys.stdout.write(md)
    print(f'sample_efficiency: {out}, {table_path}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
