"""Mode counting of the multi-modality figure, and the command end to end on a tiny actor."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from i2d_policy.actions import DEFAULT_ACTION_SPACE
from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.multimodality import classify_modes, gap_clusters, lead_gap, main, to_map

from .conftest import tiny_dpa_config


def test_classify_modes_on_synthetic_trajectories():
    a = DEFAULT_ACTION_SPACE
    left, right, keep = a.n_bins - 1, 0, a.zero_bin
    bins = np.array([[left] * 9,                    # full lane change left: +4.09 m
                     [keep] * 4 + [left] * 5,        # starts late, still left: +2.27 m
                     [keep] * 9,                     # straight
                     [keep] * 7 + [left] + [right],  # wiggle, ends at 0
                     [keep] * 8 + [left + 0],        # +0.45 m: within a quarter lane: keep
                     [right] * 9,                    # right
                     [right] * 6 + [keep] * 3])      # -2.73 m: right
    final = a.bins_to_waypoints(bins)[:, -1, 1]
    modes = classify_modes(final, lane_width=4.0)
    assert modes.labels == ['left', 'left', 'keep', 'keep', 'keep', 'right', 'right']
    assert modes.counts == {'left': 2, 'keep': 3, 'right': 2} and modes.n_modes == 3
    assert modes.threshold == 1.0 and '3 mode(s)' in modes.summary()
    assert classify_modes([1.0, -1.0], 4.0).counts['keep'] == 2  # the threshold itself is keep
    only_right = classify_modes([-3.0, -4.0], 4.0)
    assert only_right.n_modes == 1 and only_right.counts == {'left': 0, 'keep': 0, 'right': 2}
    assert classify_modes([0.9], 3.0, keep_fraction=0.2).labels == ['left']
    with pytest.raises(ValueError):
        classify_modes([np.nan], 4.0)
    with pytest.raises(ValueError):
        classify_modes([0.0], 0.0)


def test_gap_clusters_and_frames():
    assert gap_clusters([3.9, -4.0, 0.1, 4.1, -3.8, 0.0], 1.0) == [(-4.0, -3.8, 2), (0.0, 0.1, 2), (3.9, 4.1, 2)]
    assert gap_clusters([], 1.0) == []
    assert len(gap_clusters(np.linspace(-4, 4, 50), 1.0)) == 1  # a continuum is one cluster
    # base_link -> map: a car at (10, 5) heading +90 deg; 1 m ahead is (10, 6), 1 m left is (9, 5).
    m = to_map(np.array([[1.0, 0.0], [0.0, 1.0]]), 10.0, 5.0, math.pi / 2)
    assert m == pytest.approx(np.array([[10.0, 6.0], [9.0, 5.0]]))
    traffic = np.array([[8.0, 0.3, 0, 5, 2], [-6.0, 0.0, 0, 5, 2], [4.0, 4.0, 0, 5, 2]])
    assert lead_gap(traffic, 4.0) == 8.0 and lead_gap(traffic[1:], 4.0) is None


def test_command_end_to_end_on_a_tiny_actor(tmp_path, capsys):
    torch.manual_seed(0)
    ckpt = DiffusionPolicyActor(tiny_dpa_config(n_steps=5)).save(tmp_path / 'tiny.pt')
    out = tmp_path / 'img' / 'mm.png'
    assert main(['--checkpoint', str(ckpt), '--scenario', 'test_traffic', '--seed', '0', '--samples', '8',
                 '--out', str(out)]) == 0
    text = capsys.readouterr().out
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    line = next(ln for ln in text.splitlines() if 'counts left=' in ln)
    counts = dict(kv.split('=') for kv in line.split('counts ')[1].split())
    assert sum(int(counts[m]) for m in ('left', 'keep', 'right')) == 8
    assert 1 <= int(counts['modes']) <= 3
    assert 'context of 3 frames' in text and 'm ahead' in text  # P + 1 = 3; the slow car is ahead
