"""export_actor: a training checkpoint -> an actor-only checkpoint with its provenance."""
from __future__ import annotations

import json

import pytest
import torch

from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.export_actor import main, sha256

from .conftest import tiny_dpa_config


def test_export_keeps_weights_and_provenance_drops_resume_state(tmp_path, capsys):
    actor = DiffusionPolicyActor(tiny_dpa_config())
    opt = torch.optim.Adam(actor.parameters())
    run = tmp_path / 'run'
    src = run / 'checkpoint.pt'
    actor.save(src, extra={'iteration': 7, 'env_steps': 1792, 'optimizers': {'policy': opt.state_dict()},
                           'ranks': [{'rng': torch.zeros(3)}], 'train_config': {'run': {'seed': 3}}})
    (run / 'eval.json').write_text(json.dumps({'after_route_completion': 42.0}))
    dest = tmp_path / 'models' / 'dpa.pt'
    assert main([str(src), str(dest), '--note', 'unit test']) == 0
    assert 'iteration 7' in capsys.readouterr().out

    payload = torch.load(dest, weights_only=True)
    extra = payload['extra']
    assert 'optimizers' not in extra and 'ranks' not in extra
    assert extra['iteration'] == 7 and extra['env_steps'] == 1792 and extra['train_config'] == {'run': {'seed': 3}}
    assert extra['source'] == {'file': 'checkpoint.pt', 'sha256': sha256(src)}
    assert extra['eval'] == {'after_route_completion': 42.0} and extra['note'] == 'unit test'
    loaded = DiffusionPolicyActor.from_checkpoint(dest)
    for (k, a), (_, b) in zip(actor.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    assert not list(dest.parent.glob('*.tmp*'))


def test_export_of_a_bad_file_fails_clearly_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / 'checkpoint.pt'
    bad.write_bytes(b'not a checkpoint')
    dest = tmp_path / 'out.pt'
    assert main([str(bad), str(dest)]) == 1
    assert 'not a readable DPA checkpoint' in capsys.readouterr().err
    assert not dest.exists()


def test_export_records_the_eta_to_drive_with_and_the_planners_use_it(tmp_path, capsys):
    """export_actor --eta: the checkpoint names its read-out; the dpa_policy core and evaluate's
    dpa spec take it unless given an eta, a checkpoint without one gives 0, a bad value is refused."""
    from i2d_policy.dpa_policy_node import DPAPlanner, DPAPlannerConfig, PlannerSetupError
    from i2d_policy.evaluate import build_planner, parse_planner
    src = tmp_path / 'checkpoint.pt'
    DiffusionPolicyActor(tiny_dpa_config()).save(src)
    plain, deployed = tmp_path / 'plain.pt', tmp_path / 'eta1.pt'
    assert main([str(src), str(plain)]) == 0 and main([str(src), str(deployed), '--eta', '1']) == 0
    assert DiffusionPolicyActor.checkpoint_eta(plain) is None
    assert DiffusionPolicyActor.checkpoint_eta(deployed) == 1.0
    assert main([str(src), str(tmp_path / 'bad.pt'), '--eta', '2']) == 1
    assert 'eta must be in [0, 1]' in capsys.readouterr().err and not (tmp_path / 'bad.pt').exists()

    def planner_eta(path, **kw):
        return DPAPlanner(DPAPlannerConfig(checkpoint=str(path), fast_path='eager', warmup=0,
                                           encoder_threads=0, **kw)).eta
    assert planner_eta(deployed) == 1.0 and planner_eta(plain) == 0.0 and planner_eta(deployed, eta=0.0) == 0.0
    assert build_planner(parse_planner(f'dpa:{deployed}')).info['eta'] == 1.0
    assert build_planner(parse_planner(f'dpa:{deployed}:eta=0')).info['eta'] == 0.0
    assert build_planner(parse_planner(f'dpa:{plain}')).info['eta'] == 0.0
    payload = torch.load(deployed, weights_only=True)
    payload['extra']['deploy'] = {'eta': 'fast'}
    torch.save(payload, tmp_path / 'odd.pt')
    with pytest.raises(PlannerSetupError, match='deploy.eta'):
        planner_eta(tmp_path / 'odd.pt')
