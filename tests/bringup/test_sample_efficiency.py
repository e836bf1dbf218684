"""sample_efficiency: the curves of train_i2d runs, evaluate folders and SB3 runs on one picture."""
from __future__ import annotations

import csv
from pathlib import Path

import pytest

from i2d_bringup import sample_efficiency as se


def _write(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _fixture(tmp_path: Path):
    i2d = tmp_path / 'i2d'
    base = dict(world_model_steps=10, ppo_iterations=4, imagined_steps=512, imagined_return=1.0, wall_time_s=5)
    _write(i2d / 'curve.csv', [
        dict(iteration=1, online_steps=1000, success_rate='', route_completion='', return_mean='',
             infractions_per_km='', episodes='', **base),   # not evaluated: left out
        dict(iteration=2, online_steps=2000, success_rate=10.0, route_completion=30.0, return_mean=500.0,
             infractions_per_km=5.0, episodes=40, **base)])
    ev = tmp_path / 'eval'
    _write(ev / 'table.csv', [dict(planner='x', episodes=40, success_rate=0.0, route_completion=20.0,
                                   infractions_per_km=9.0, return_mean=300.0)])
    sb3 = tmp_path / 'sb3'
    _write(sb3 / 'curve.csv', [
        dict(online_steps=4096, scenario='a', episodes=4, success_rate=50.0, route_completion=60.0,
             infractions_per_km=2.0, return_mean=100.0),
        dict(online_steps=4096, scenario='b', episodes=12, success_rate=0.0, route_completion=20.0,
             infractions_per_km=6.0, return_mean=300.0)])
    return i2d, ev, sb3


def test_reads_each_source_and_pools_sb3_by_episodes(tmp_path):
    i2d, ev, sb3 = _fixture(tmp_path)
    [p] = se.read_i2d(f'{i2d}:prior=500').points
    assert (p.online_steps, p.route_completion, p.episodes) == (2500, 30.0, 40)
    curves: dict = {}
    se.read_eval(f'MF=1024:{ev}', curves)
    assert curves['MF'].points[0].online_steps == 1024 and curves['MF'].kind == 'model-free'
    two = tmp_path / 'two'
    _write(two / 'table.csv', [dict(planner='a', episodes=40, success_rate=0.0, route_completion=1.0,
                                    infractions_per_km=9.0, return_mean=3.0),
                               dict(planner='b', episodes=40, success_rate=5.0, route_completion=2.0,
                                    infractions_per_km=8.0, return_mean=4.0)])
    with pytest.raises(se.SourceError, match='name one'):
        se.read_eval(f'X=1:{two}', curves)
    se.read_eval(f'X=1:{two}#b', curves)
    assert curves['X'].points[0].route_completion == 2.0
    [q] = se.read_sb3(str(sb3)).points
    assert q.episodes == 16 and q.success_rate == pytest.approx(12.5) and q.route_completion == pytest.approx(30.0)
    with open(sb3 / 'curve.csv', 'a') as f:   # the run's own pooled row wins
        f.write('4096,all,16,10.0,31.0,4.0,250.0\n')
    [q] = se.read_sb3(str(sb3)).points
    assert (q.episodes, q.success_rate, q.route_completion) == (16, 10.0, 31.0)


def test_main_writes_the_picture_and_table(tmp_path, capsys):
    i2d, ev, sb3 = _fixture(tmp_path)
    out = tmp_path / 'out' / 'se.png'
    assert se.main(['--i2d', f'{i2d}:label=I2D', '--eval', f'MF=1024:{ev}', '--sb3', str(sb3), '--out', str(out)]) == 0
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    md = out.with_suffix('.md').read_text()
    assert '| I2D | 2000 | 10.0 | 30.0 |' in md and '| MF | 1024 |' in md and md.count('\n') == 5


def test_a_bad_source_is_named_not_a_traceback(tmp_path, capsys):
    assert se.main(['--eval', f'MF=1024:{tmp_path / "nowhere"}', '--out', str(tmp_path / 'x.png')]) == 2
    assert 'nowhere/table.csv not found' in capsys.readouterr().err
    assert se.main(['--eval', 'no-steps-here', '--out', str(tmp_path / 'x.png')]) == 2
    i2d, _, _ = _fixture(tmp_path)
    _write(i2d / 'curve.csv', [dict(iteration=1, online_steps=10, route_completion='')])
    assert se.main(['--i2d', str(i2d), '--out', str(tmp_path / 'x.png')]) == 2
    assert 'no evaluated iteration' in capsys.readouterr().err
