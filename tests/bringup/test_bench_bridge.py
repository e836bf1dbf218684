"""bench_bridge end to end on a short run: both sides tick, the camera variant sends frames."""
from __future__ import annotations

from i2d_bringup import bench_bridge


def test_short_benchmark_run_reports_both_sides(tmp_path, capsys):
    out = tmp_path / 'bench.md'
    assert bench_bridge.main(['--scenario', 'test_straight', '--seconds', '1', '--rounds', '1', '--camera',
                              '--write', str(out)]) == 0
    text = capsys.readouterr().out
    assert 'round 1: bare' in text and 'with a camera reader' in text and 'median ratio ROS/bare' in text
    row = out.read_text()
    assert row.startswith('| ') and '--camera' in row and row.count('|') == 10


def test_follower_only_loop_runs(capsys):
    assert bench_bridge.main(['--scenario', 'test_straight', '--seconds', '1', '--rounds', '1',
                              '--planner', 'none']) == 0
    text = capsys.readouterr().out
    assert 'lockstep timeouts 0' in text and 'median ratio ROS/bare' in text
