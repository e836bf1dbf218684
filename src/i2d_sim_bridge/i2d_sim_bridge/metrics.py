"""The paper's driving metrics over episodes (section IV "Metrics").

- Success rate (SR %): episodes with route completion >= 90 % and zero infractions.
- Route completion (RC %): progress along the route, averaged over episodes.
- Infractions/km: collisions plus off-road events per kilometre driven (all episodes pooled).
- Episodic return: the sum of the per-tick reward over an episode.

Computed from the final StepStatus (or TickStatus) of each episode, so the same code serves the ROS
graph (``drive``), the ROS-free simulator and the evaluation scripts.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable, Sequence

SUCCESS_ROUTE_COMPLETION = 0.9


@dataclass(frozen=True)
class EpisodeResult:
    scenario: str
    seed: int
    steps: int
    route_completion: float   # 0..1
    distance_driven: float    # m
    infractions: int
    episode_return: float
    end_reason: str
    lockstep_timeouts: int = 0
    wall_time: float = 0.0    # s

    @property
    def success(self) -> bool:
        return self.route_completion >= SUCCESS_ROUTE_COMPLETION and self.infractions == 0

    @property
    def sim_time(self) -> float:
        return self.steps * 0.05

    @classmethod
    def from_status(cls, status, seed: int, wall_time: float = 0.0) -> 'EpisodeResult':
        """From the last status of an episode (StepStatus message or TickStatus)."""
        return cls(scenario=str(status.scenario), seed=int(seed), steps=int(status.step),
                   route_completion=float(status.route_completion),
                   distance_driven=float(status.distance_driven),
                   infractions=int(status.infractions),
                   episode_return=float(status.episode_return), end_reason=str(status.end_reason),
                   lockstep_timeouts=int(getattr(status, 'lockstep_timeouts', 0)),
                   wall_time=float(wall_time))

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d['success'] = self.success
        return d


def summarize(results: Sequence[EpisodeResult]) -> dict:
    """SR %, mean RC %, infractions per km, mean and std of the return, over ``results``."""
    n = len(results)
    if n == 0:
        raise ValueError('no episodes to summarize')
    km = sum(r.distance_driven for r in results) / 1000.0
    infractions = sum(r.infractions for r in results)
    returns = [r.episode_return for r in results]
    mean_ret = sum(returns) / n
    std_ret = (sum((x - mean_ret) ** 2 for x in returns) / n) ** 0.5
    return {
        'episodes': n,
        'success_rate': 100.0 * sum(r.success for r in results) / n,
        'route_completion': 100.0 * sum(r.route_completion for r in results) / n,
        'infractions_per_km': infractions / km if km > 0 else float('nan'),
        'infractions': infractions,
        'km_driven': km,
        'return_mean': mean_ret,
        'return_std': std_ret,
    }


def format_table(results: Iterable[EpisodeResult]) -> str:
    rows = [f'{"scenario":<22} {"seed":>5} {"steps":>6} {"RC %":>6} {"infr":>4} {"return":>8}  end']
    for r in results:
        rows.append(f'{r.scenario:<22} {r.seed:>5} {r.steps:>6} {100 * r.route_completion:>6.1f} '
                    f'{r.infractions:>4} {r.episode_return:>8.2f}  {r.end_reason}')
    return '\n'.join(rows)
