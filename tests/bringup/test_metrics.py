"""The paper's driving metrics, against hand-computed values."""
import pytest

from i2d_sim_bridge.metrics import EpisodeResult, summarize


def _r(rc, km, infr, ret):
    return EpisodeResult(scenario='x', seed=0, steps=100, route_completion=rc,
                         distance_driven=km * 1000, infractions=infr, episode_return=ret,
                         end_reason='')


def test_success_needs_90_percent_and_no_infraction():
    assert _r(0.9, 0.1, 0, 1).success
    assert not _r(0.89, 0.1, 0, 1).success
    assert not _r(1.0, 0.1, 1, 1).success


def test_summary_values():
    s = summarize([_r(1.0, 0.2, 0, 10.0), _r(0.5, 0.3, 2, 4.0)])
    assert s['success_rate'] == pytest.approx(50.0)
    assert s['route_completion'] == pytest.approx(75.0)
    assert s['infractions_per_km'] == pytest.approx(2 / 0.5)
    assert s['return_mean'] == pytest.approx(7.0)
    assert s['return_std'] == pytest.approx(3.0)
    with pytest.raises(ValueError):
        summarize([])
