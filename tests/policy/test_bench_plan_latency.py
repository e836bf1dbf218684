"""bench_plan_latency runs end to end on a tiny checkpoint: in-core variants and node processes."""
from __future__ import annotations

import torch

from i2d_policy import bench_plan_latency as B
from i2d_policy.dpa import DiffusionPolicyActor

from .conftest import tiny_dpa_config


def test_report_has_every_variant_and_node(tmp_path, capsys):
    torch.manual_seed(0)
    ckpt = DiffusionPolicyActor(tiny_dpa_config(n_steps=5)).save(tmp_path / 'tiny.pt')
    out = tmp_path / 'report.md'
    assert B.main(['--checkpoint', str(ckpt), '--plans', '3', '--paths', 'eager', 'traced',
                   '--encoder-threads', '1', '2', '--ros', '--ros-paths', 'traced', '--ros-warmup', '1', '--ros-gap', '0.01',
                   '--log-dir', str(tmp_path / 'logs'), '--out', str(out)]) == 0
    text = out.read_text()
    for name in ('eager_enc1', 'eager_enc2', 'traced_enc1', 'traced_enc2'):
        assert f'| `{name}` |' in text, name
    assert 'Through ROS' in text and '| `traced_enc1` | **' in text and '| `traced_enc2` | **' in text
    assert '1/2 in the state encoder' in text and '0.01 s between requests' in text
    # which path ran: torch's SIMD level, the precision, and what each node process reported
    assert f'torch CPU capability {torch.backends.cpu.get_cpu_capability()}, precision fp32' in text
    assert '- node `traced_enc1`: ' in text and ', traced, cpu,' in text


def test_onnx_variant_reports_the_path_it_ran(tmp_path):
    torch.manual_seed(0)
    ckpt = DiffusionPolicyActor(tiny_dpa_config(n_steps=5)).save(tmp_path / 'tiny.pt')
    out = tmp_path / 'report.md'
    assert B.main(['--checkpoint', str(ckpt), '--plans', '2', '--paths', 'unrolled', 'onnx',
                   '--encoder-threads', '1', '--out', str(out)]) == 0
    text = out.read_text()
    assert '| `unrolled` |' in text and '| `onnx` |' in text   # not '(ran unrolled)': onnxruntime is here
    import onnxruntime
    assert f'onnxruntime {onnxruntime.__version__}' in text
