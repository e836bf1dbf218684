"""evaluate: planner specs, the evaluation seed space, the command's tables, pictures and determinism."""
from __future__ import annotations

import csv
import json
import sys
import types

import pytest
from PIL import Image

from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.evaluate import (build_planner, cell_seeds, main, parse_planner, replay_episode, resolve_scenarios,
                                 run_cell, same_result)
from i2d_policy.evaluate_policy import rule_plans
from i2d_sim_bridge.scenarios import PAPER_SCENARIOS, SCENARIOS

from .conftest import tiny_dpa_config


def test_planner_specs():
    assert parse_planner('keep').kind == 'keep'
    s = parse_planner('dpa')
    assert (s.kind, s.path, s.options) == ('dpa', None, {})
    s = parse_planner('dpa:runs/x/checkpoint.pt:eta=1')
    assert (s.path, s.options) == ('runs/x/checkpoint.pt', {'eta': 1})
    assert parse_planner('dpa::eta=0.5:name=mine').options == {'eta': 0.5, 'name': 'mine'}
    assert parse_planner('oracle:horizon=12:greedy=true').options == {'horizon': 12, 'greedy': True}
    assert parse_planner('sb3:m.zip').path == 'm.zip'
    for bad in ('nope', 'sb3', 'keep:x', 'rule:eta=1', 'dpa:a.pt:b.pt', 'dpa:x.pt:temp=2', 'oracle:some/path'):
        with pytest.raises(ValueError):
            parse_planner(bad)


def test_paper_means_the_ten_non_test_scenarios():
    names = resolve_scenarios(['paper'])
    assert names == list(PAPER_SCENARIOS) and len(names) == 10
    assert not any(SCENARIOS[n].test for n in names)
    assert resolve_scenarios(['test_traffic', 'paper', 'test_traffic'])[0] == 'test_traffic'
    with pytest.raises(KeyError):
        resolve_scenarios(['no_such_road'])


def test_eval_seeds_give_odd_episode_seeds_the_same_for_every_planner_and_replays_reproduce_them():
    keep, rule = build_planner(parse_planner('keep')), build_planner(parse_planner('rule'))
    seeds = {s: cell_seeds(s, 2, 1) for s in (1, 2)}
    assert all(x % 2 == 1 for s in range(20) for x in cell_seeds(s, 4, 3))
    assert seeds[1] != seeds[2] and len(set(seeds[1])) == 2
    k_eps, _ = run_cell(keep, 'test_traffic', 1, 2, 1)
    r_eps, steps = run_cell(rule, 'test_traffic', 1, 2, 1)
    assert [e.result.seed for e in k_eps] == [e.result.seed for e in r_eps] == seeds[1]
    assert steps == sum(len(e.plans) for e in r_eps)   # one sub-env: nothing stepped outside the counted episodes
    assert all(e.result.end_reason == 'collision' for e in k_eps)
    assert all(e.result.success for e in r_eps)
    for e in k_eps[:1] + r_eps[:2]:
        trace, replay, frames = replay_episode('test_traffic', e.result.seed, e.plans, frames=True)
        assert same_result(replay, e.result), (replay, e.result)
        assert trace.end_reason == e.result.end_reason and len(frames) == len(e.plans)
    # more sub-envs: other starts (documented), still odd and still one per episode
    two, steps = run_cell(keep, 'test_traffic', 1, 2, 2)
    assert [e.result.seed for e in two] == cell_seeds(1, 2, 2) != seeds[1]
    assert steps >= sum(len(e.plans) for e in two)


def _read(out):
    data = json.loads((out / 'episodes.json').read_text())
    return data, (out / 'table.csv').read_text(), (out / 'per_scenario.csv').read_text()


def test_command_on_a_tiny_budget_writes_tables_and_pictures_and_repeats_exactly(tmp_path, capsys):
    ckpt = tmp_path / 'tiny.pt'
    DiffusionPolicyActor(tiny_dpa_config()).save(ckpt)
    args = ['--planner', 'keep', '--planner', 'rule', '--planner', f'dpa:{ckpt}:eta=1:name=tiny dpa',
            '--scenarios', 'test_traffic', '--seeds', '1', '2', '--episodes', '2', '--pictures', '1', '--video']
    out = tmp_path / 'a'
    assert main(args + ['--out', str(out)]) == 0
    text = capsys.readouterr().out
    assert 'x 2 episode(s) = 12 episodes in 6 cells' in text.splitlines()[0]
    progress = [ln for ln in text.splitlines() if ln.startswith('[')]
    assert len(progress) == 6 and all('ETA' in ln and 'policy steps/s' in ln for ln in progress)
    assert 'WARNING' not in text   # every replayed episode reproduced its metrics
    data, table, per_sc = _read(out)
    rows = list(csv.DictReader(table.splitlines()))
    assert [r['planner'] for r in rows] == ['keep', 'rule (privileged)', 'tiny dpa']
    by = {r['planner']: r for r in rows}
    assert float(by['rule (privileged)']['success_rate']) == 100.0 and float(by['keep']['success_rate']) == 0.0
    assert all(int(r['episodes']) == 4 and int(r['seeds']) == 2 for r in rows)
    assert float(by['rule (privileged)']['route_completion']) > float(by['keep']['route_completion'])
    md = (out / 'table.md').read_text()
    assert md.count('\n| ') == 4 and '| rule (privileged) | 100.0 (0.0) | 100.0 (0.0) | 0.0 (0.0) |' in md
    assert len(list(csv.DictReader(per_sc.splitlines()))) == 3
    assert '| tiny dpa | test_traffic |' in (out / 'per_scenario.md').read_text()
    eps = data['episodes']
    assert len(eps) == 12
    for e in eps:
        assert e['episode_seed'] % 2 == 1 and e['eval_seed'] in (1, 2) and e['scenario'] == 'test_traffic'
        assert e['end_reason'] == e['metrics']['end_reason'] and e['metrics']['seed'] == e['episode_seed']
    starts = {p: [(e['eval_seed'], e['episode_seed']) for e in eps if e['planner'] == p] for p in by}
    assert starts['keep'] == starts['rule (privileged)'] == starts['tiny dpa']
    assert data['meta']['planners']['tiny dpa']['image_size'] == [32, 32]
    for name in ('keep.png', 'rule_privileged.png', 'tiny_dpa.png', 'comparison.png'):
        with Image.open(out / name) as im:
            assert im.size[0] > 300 and im.size[1] > 200
    pics = sorted(p.relative_to(out).as_posix() for p in (out / 'pictures').rglob('*.png'))
    assert pics == [f'pictures/{p}/test_traffic_s1_e0-0.png' for p in ('keep', 'rule_privileged', 'tiny_dpa')]
    with Image.open(out / 'pictures' / 'rule_privileged' / 'test_traffic_s1_e0-0.gif') as gif:
        assert gif.n_frames > 5 and gif.size[1] >= 192
    # the same arguments again (less the pictures), in two worker processes: the same episodes, rows, tables
    again = tmp_path / 'b'
    assert main(args[:-3] + ['--out', str(again), '--jobs', '2']) == 0
    data2, table2, per_sc2 = _read(again)
    assert data2['episodes'] == data['episodes'] and data2['rows'] == data['rows']
    assert table2 == table and per_sc2 == per_sc


def test_missing_or_bad_planners_are_refused_with_a_clear_message(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, 'i2d_policy.sb3_baselines', None)   # as if it did not exist
    monkeypatch.setitem(sys.modules, 'i2d_policy.oracle_planner', None)
    model = tmp_path / 'm.zip'
    model.write_bytes(b'')
    base = ['--scenarios', 'test_traffic', '--episodes', '1', '--out', str(tmp_path / 'o')]
    assert main(['--planner', f'sb3:{model}'] + base) == 2
    assert 'i2d_policy.sb3_baselines' in capsys.readouterr().err
    assert main(['--planner', 'oracle'] + base) == 2
    assert 'i2d_policy.oracle_planner' in capsys.readouterr().err
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(b'nope')
    assert main(['--planner', f'dpa:{bad}'] + base) == 2
    assert 'not a readable DPA checkpoint' in capsys.readouterr().err
    assert main(['--planner', 'teleport'] + base) == 2
    assert main(['--planner', 'keep', '--scenarios', 'nowhere', '--out', str(tmp_path / 'o')]) == 2


def test_oracle_options_reach_oracle_plans(tmp_path, monkeypatch):
    seen = {}

    def oracle_plans(n_envs, **kw):
        if 'nonsense' in kw:
            raise TypeError("unexpected keyword 'nonsense'")
        seen.update(kw, n_envs=n_envs)
        return rule_plans(n_envs)

    monkeypatch.setitem(sys.modules, 'i2d_policy.oracle_planner',
                        types.SimpleNamespace(oracle_plans=oracle_plans, __name__='i2d_policy.oracle_planner'))
    out = tmp_path / 'o'
    assert main(['--planner', 'oracle:horizon=7', '--scenarios', 'test_traffic', '--episodes', '1',
                 '--out', str(out)]) == 0
    assert seen == {'horizon': 7, 'n_envs': 1, 'episodes_per_env': [1]}
    assert main(['--planner', 'oracle:nonsense=1', '--scenarios', 'test_traffic', '--out', str(out)]) == 2
    data, table, _ = _read(out)
    first = data['episodes'][0]
    assert first['planner'] == 'oracle (privileged) horizon=7' and first['metrics']['success']


def test_ros_evaluation_gives_the_cores_episodes(tmp_path, capsys):
    """--ros drives the same starts through the graph in lockstep (drive: sim_bridge + rule_planner +
    pid_follower as processes); lockstep is deterministic, so every episode equals the core's."""
    args = ['--planner', 'rule', '--scenarios', 'test_traffic', '--seeds', '1', '--episodes', '2']
    assert main(args + ['--out', str(tmp_path / 'core')]) == 0
    assert main(args + ['--out', str(tmp_path / 'ros'), '--ros']) == 0
    core = json.loads((tmp_path / 'core' / 'episodes.json').read_text())['episodes']
    ros = json.loads((tmp_path / 'ros' / 'episodes.json').read_text())['episodes']
    keys = ('seed', 'steps', 'route_completion', 'infractions', 'end_reason')
    assert len(core) == len(ros) == 2
    for a, b in zip(core, ros):
        assert {k: a['metrics'][k] for k in keys} == {k: b['metrics'][k] for k in keys}
        assert abs(a['metrics']['episode_return'] - b['metrics']['episode_return']) < 1e-6
    assert (tmp_path / 'ros' / 'table.md').read_text().count('rule') >= 1
    with pytest.raises(SystemExit):
        main(args + ['--out', str(tmp_path / 'x'), '--ros', '--pictures', '1'])


def _children(pid: int) -> list[int]:
    import os

    out = []
    for name in os.listdir('/proc'):   # (a glob over /proc fails on a process that exits meanwhile)
        try:
            text = open(f'/proc/{name}/stat').read() if name.isdigit() else ''
        except OSError:
            continue
        if text and int(text[text.rfind(')') + 2:].split()[1]) == pid:
            out.append(int(name))
    return out


def test_ctrl_c_stops_the_command_and_its_workers_with_one_line_and_130_keeping_the_cells_done(tmp_path):
    """`evaluate --jobs 2` as a process: SIGINT once a cell is done -> the workers stop (none left, no
    waiting for the cells queued), one line, exit 130, no traceback; episodes.json holds the cells done."""
    import os
    import signal
    import subprocess
    import time

    out = tmp_path / 'eval'
    from signal_helpers import start_until, stop_with
    proc, lines = start_until([sys.executable, '-m', 'i2d_policy.evaluate', '--planner', 'keep', '--scenarios',
                               'test_straight', '--seeds', *map(str, range(1, 41)), '--episodes', '1', '--jobs', '2',
                               '--out', str(out)], lambda line: line.startswith('[  1/40]'), timeout=240,
                              stderr=subprocess.PIPE)
    workers = _children(proc.pid)
    t0 = time.monotonic()
    text, err = stop_with(proc, lines, signal.SIGINT, timeout=60)
    stop_s = time.monotonic() - t0
    assert proc.returncode == 130, text + err
    assert err.strip().splitlines() == ['evaluate: stopped on SIGINT'], err
    assert stop_s < 30, stop_s
    def alive(pids):
        out = []
        for p in pids:
            try:
                if open(f'/proc/{p}/stat').read().rsplit(') ', 1)[1][0] != 'Z':
                    out.append(p)
            except OSError:
                pass
        return out

    deadline = time.monotonic() + 10   # (the resource tracker leaves once the parent's pipe closes)
    while alive(workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert workers and not alive(workers), workers
    data = json.loads((out / 'episodes.json').read_text())
    done = sum(ln.startswith('[') for ln in text.splitlines())
    assert 1 <= len(data['episodes']) == done < 40
    print(f'evaluate --jobs 2: exit 130 {stop_s:.1f} s after SIGINT, {done} of 40 cells kept')
