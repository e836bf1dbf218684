"""export_actor: a training checkpoint -> an actor-only checkpoint with its provenance."""
from __future__ import annotations

import json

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
