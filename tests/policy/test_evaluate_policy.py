"""evaluate_policy: identical starts for every planner, the references, the command's outputs."""
from __future__ import annotations

import json

import numpy as np

from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.evaluate_policy import keep_plan, main, rule_plans, run_episodes
from i2d_policy.policy_env import SimEnvConfig

from .conftest import tiny_dpa_config

ENV = SimEnvConfig.with_camera(32, 32, scenarios=('test_traffic', 'test_straight'))


def test_same_starts_for_every_planner_and_the_rule_planner_beats_keep():
    keep = run_episodes(keep_plan(), ENV, episodes=3, seed=5, n_envs=2)
    plan, reset = rule_plans(2)
    rule = run_episodes(plan, ENV, episodes=3, seed=5, n_envs=2, on_reset=reset)
    assert [(r.scenario, r.seed) for r in keep] == [(r.scenario, r.seed) for r in rule]
    assert len(keep) == 3
    # test_traffic: keeping the lane hits the slow car; the privileged planner passes it
    by = {(r.scenario, r.seed): r for r in rule}
    for k in keep:
        if k.scenario == 'test_traffic':
            assert k.end_reason == 'collision' and by[(k.scenario, k.seed)].success
    again = run_episodes(keep_plan(), ENV, episodes=3, seed=5, n_envs=2)
    assert [r.episode_return for r in again] == [r.episode_return for r in keep]


def test_command_writes_rows_for_each_planner(tmp_path, capsys):
    ckpt = tmp_path / 'a.pt'
    DiffusionPolicyActor(tiny_dpa_config()).save(ckpt)
    out = tmp_path / 'eval'
    assert main(['--checkpoint', str(ckpt), '--scenarios', 'test_straight', '--episodes', '2', '--envs', '2',
                 '--etas', '0', '1', '--out', str(out)]) == 0
    text = capsys.readouterr().out
    for name in ('dpa eta=0', 'dpa eta=1', 'keep', 'rule (privileged)'):
        assert name in text
    data = json.loads((out / 'eval.json').read_text())
    assert set(data['rows']) == {'dpa eta=0', 'dpa eta=1', 'keep', 'rule (privileged)'}
    assert all(len(v) == 2 for v in data['episodes'].values())
    assert (out / 'eval.png').stat().st_size > 0
    assert np.isfinite(data['rows']['keep']['route_completion'])
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(b'nope')
    assert main(['--checkpoint', str(bad)]) == 1


def test_progress_lines_say_episodes_rate_and_eta_and_change_nothing():
    cfg = SimEnvConfig.with_camera(32, 32, scenarios=('test_straight',))
    lines: list[str] = []
    quiet = run_episodes(keep_plan(), cfg, 2, seed=1, n_envs=2)
    told = run_episodes(keep_plan(), cfg, 2, seed=1, n_envs=2, progress=lines.append, progress_every=0.0)
    assert [e.as_dict() for e in told] == [e.as_dict() for e in quiet]
    assert lines and all('policy steps/s' in ln and 'ETA' in ln for ln in lines)
    assert lines[-1].startswith('2/2 episodes')
