"""``drive``: start the stack as separate processes, drive N episodes, print the metrics.

The README's main job. It starts ``sim_bridge``, a planner (``dpa_policy``, the diffusion policy
actor, by default with the checkpoint that ships in ``i2d_policy``'s share folder, or the
privileged ``rule_planner`` with ``--planner rule``), ``pid_follower`` and
optionally ``bag_recorder`` with the loopback DDS settings on their own
``ROS_DOMAIN_ID``, waits until the graph is connected, then for each episode calls ``sim/reset``
and follows ``sim/status`` until the episode ends. A node that dies is reported with its output and
the script exits non-zero; so is, in lockstep, a node that stops answering (``--stall-timeout``:
what the bridge waits for, from which node, :mod:`.stall`). Ctrl-C or SIGTERM stops the nodes, closes
the bag, prints one line with the episode so far and the metrics, and exits 130 / 143.

    drive --scenario day_straight --episodes 2 --seed 0 --record runs/bags/demo
    drive --planner rule --scenario noon_curves  # the privileged rule-based planner
    drive --checkpoint runs/dpa/demo/checkpoint.pt --scenario test_traffic
    drive --random-init                         # wiring smoke test: an untrained actor
    drive --checkpoint ckpt.pt --eta 1 --episode-seeds 0 2 4 6 --max-policy-steps 200 --record bag
                                                # a budget of online steps (how train_i2d collects)

With ``--planner dpa`` the bridge's camera is set to the frame size the checkpoint was trained
on (``--camera-size`` overrides it; a mismatch then fails at the planner's start).

Per-episode metrics go to stdout; ``<run-dir>/metrics.json`` keeps them. Pictures (``--no-plot``
turns them off): ``<run-dir>/episode-<n>-topdown.png`` per episode, a partial one cut short by a
stop, a stall or a dead node included: the road and its lanes, the traffic at a few instants
(from ``sim/traffic``, which ``drive`` then subscribes), the ego's path (``odom``) coloured by
time, where the episode ended and why (:mod:`.episode_topdown`, drawn by
:func:`i2d_sim_bridge.topdown.draw_topdown` as ``evaluate --pictures`` draws its own), and
``<run-dir>/trajectories.png``, every episode's path on the road. A picture that fails is
reported and costs the run nothing else.

``--imagine`` (``make run`` sets it) starts the ``diffdreamer`` node as one more process of the
graph (the shipped world model, or ``--world-model PATH``), keeps the last episode's policy-step
frames and plans, and after the last episode asks ``world_model/imagine`` for four futures of the
point H policy steps before that episode's end: constant left, straight, constant right and the
plan the planner chose there. ``<run-dir>/imagined.png`` shows them under the frames that were
recorded, ``imagined.json`` their plans, predicted rewards and pixel errors (``imagined.py``).

``--view`` also starts ``foxglove_view``: the graph live in the Foxglove app on
``ws://127.0.0.1:<--view-port>`` (layout: ``docs/foxglove/i2d_layout.json``; with ``--imagine``
it also shows the world model's futures of the current plan).

``--video`` writes ``<run-dir>/episode-<n>.mp4`` per episode: the camera frame of each policy step
with the plan made there drawn on it (``episode_video.py``).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import signal
import sys
import time
from pathlib import Path

from i2d_common.dds import apply_to_process, free_domain_id, ros_environment
from i2d_common.graceful_stop import entry_point, exit_code, stop_line, stop_signal

from .processes import NodeDied, NodeSpec, Stack

PLANNERS = ('dpa', 'rule')
"""--planner choices, the default first."""

SHIPPED_CHECKPOINT = ('i2d_policy', 'models/dpa_default.pt')
"""(package, path in its share folder) of the DPA checkpoint ``--planner dpa`` uses by default
(src/i2d_policy/models/README.md says how it was trained and what it scores)."""


def shipped_checkpoint() -> Path:
    """Where the installed workspace keeps the shipped DPA checkpoint (it may be missing)."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    pkg, rel = SHIPPED_CHECKPOINT
    try:
        return Path(get_package_share_directory(pkg)) / rel
    except PackageNotFoundError:
        return Path('install') / pkg / 'share' / pkg / rel


def checkpoint_image_size(path: Path) -> tuple[int, int]:
    """(width, height) of the frames a DPA checkpoint was trained on (ValueError if unreadable)."""
    from i2d_policy.dpa import DiffusionPolicyActor

    h, w = DiffusionPolicyActor.checkpoint_image_size(path)
    return w, h


DEFAULT_TICKS_PER_POLICY_STEP = 10
"""The bridge's default ticks per policy step (``i2d_sim_bridge.driving_env.EnvConfig``, which takes
seconds to import; tests/bringup/test_train_i2d.py checks that the two agree)."""


def policy_steps(ticks: int, ticks_per_policy_step: int) -> int:
    """Policy steps (plans) of an episode that ended after ``ticks`` ticks: one on every
    ``plan_due`` tick 0, T, 2T, ... before the final tick (the bridge never plans on it)."""
    return max(1, -(-int(ticks) // int(ticks_per_policy_step)))


DEFAULT_RECORD_TOPICS = ('camera/image_raw', 'camera/camera_info', 'odom', 'sim/status',
                         'sim/traffic', 'plan', 'cmd')


def episode_seeds(args) -> list[int]:
    """The episode seeds to drive: ``--episode-seeds``, else ``--seed`` + 0 .. ``--episodes`` - 1."""
    if args.episode_seeds:
        return [int(v) for v in args.episode_seeds]
    return [args.seed + i for i in range(args.episodes)]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog='drive', description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument('--scenario', default='day_straight', help='scenario name (docs/scenarios.md)')
    p.add_argument('--episodes', type=int, default=1, help='episodes to drive')
    p.add_argument('--seed', type=int, default=0, help='seed of the first episode (+1 per episode)')
    p.add_argument('--episode-seeds', type=int, nargs='+', default=None, metavar='S',
                   help='drive exactly these episode seeds, in order (overrides --seed and --episodes; '
                        "how `evaluate --ros` plays the evaluation starts)")
    p.add_argument('--mode', choices=('lockstep', 'realtime'), default='lockstep')
    p.add_argument('--planner', choices=PLANNERS, default=PLANNERS[0],
                   help="'dpa': the diffusion policy actor on camera frames; "
                        "'rule': the privileged rule-based planner (reads ground truth)")
    p.add_argument('--checkpoint', type=Path, default=None,
                   help='--planner dpa: the DPA checkpoint (DiffusionPolicyActor.save); default: the '
                        'shipped one, share/i2d_policy/models/dpa_default.pt')
    p.add_argument('--eta', type=float, default=None,
                   help="--planner dpa: DDIM eta (default: the checkpoint's recommendation, export_actor "
                        '--eta, else 0), 0 = deterministic plans, up to 1 = stochastic '
                        '(exploration, e.g. to record world-model data)')
    p.add_argument('--random-init', action='store_true',
                   help='--planner dpa: no checkpoint, an untrained random-init actor (smoke tests)')
    p.add_argument('--explore', type=float, default=0.0,
                   help='--planner rule: probability per plan of an exploration excursion (a random '
                        'straight line held for a few plans, seeded by --seed; for world-model data)')
    p.add_argument('--explore-steps', type=int, nargs=2, metavar=('MIN', 'MAX'), default=None,
                   help='--explore: plans an excursion lasts, drawn in [MIN, MAX] (default: RulePlannerConfig)')
    p.add_argument('--imagine', action='store_true',
                   help="also start the world model (diffdreamer) and write <run-dir>/imagined.png: its futures "
                        "for left / straight / right / the planner's plan, H policy steps before the last "
                        "episode's end, beside the recorded frames")
    p.add_argument('--world-model', type=Path, default=None, metavar='PATH',
                   help='--imagine: the DiffDreamer checkpoint (DiffDreamer.save); default: the shipped one, '
                        'share/i2d_world_model/models/diffdreamer_default.pt')
    p.add_argument('--view', action='store_true',
                   help='also start foxglove_view: the graph live in the Foxglove app on ws://127.0.0.1:PORT '
                        '(layout docs/foxglove/i2d_layout.json)')
    p.add_argument('--view-port', type=int, default=8765, metavar='PORT', help='--view: the WebSocket port')
    p.add_argument('--video', action='store_true',
                   help='write <run-dir>/episode-<n>.mp4: each policy step\'s camera frame with its plan drawn on it')
    p.add_argument('--record', type=Path, default=None, help='write a rosbag2 (mcap) to this path')
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    p.add_argument('--record-topics', nargs='+', default=list(DEFAULT_RECORD_TOPICS))
    p.add_argument('--camera-size', type=int, nargs=2, metavar=('W', 'H'), default=None)
    p.add_argument('--ticks-per-policy-step', type=int, default=None,
                   help=f'simulation ticks per policy step (default: the bridge\'s, {DEFAULT_TICKS_PER_POLICY_STEP})')
    p.add_argument('--max-policy-steps', type=int, default=0, metavar='N',
                   help='start no further episode once N policy steps (plans) were driven in all; the '
                        'episode that reaches N runs to its end (0 = no limit; a budget of online steps)')
    p.add_argument('--domain-id', type=int, default=None, help='ROS_DOMAIN_ID (default: a free one)')
    p.add_argument('--run-dir', type=Path, default=None, help='logs and metrics (default runs/drive-<time>)')
    p.add_argument('--connect-timeout', type=float, default=120.0,
                   help='s to wait for the graph (returns as soon as it is connected; node start-up, torch import included, is slow on a busy machine)')
    p.add_argument('--episode-timeout', type=float, default=1800.0, help='wall s per episode at most')
    p.add_argument('--respawn', type=int, default=0, metavar='N',
                   help='restart a node that dies, up to N times per node: the episode it cut short is '
                        'reported (metrics.json "interrupted") and the next episode runs; 0: a dead node '
                        'ends the run')
    p.add_argument('--stall-timeout', type=float, default=30.0,
                   help='wall s a node may leave the graph waiting (lockstep: the cmd / plan of a tick; any '
                        'mode: sim/status) before drive reports which and exits 1 (0 = wait on)')
    p.add_argument('--quiet', action='store_true', help='no per-second progress lines')
    p.add_argument('--no-plot', action='store_true',
                   help='no pictures: neither episode-<n>-topdown.png nor trajectories.png (and no sim/traffic '
                        'subscription of drive\'s own)')
    args = p.parse_args(argv)
    if args.episode_seeds:
        args.episodes = len(args.episode_seeds)
    if args.max_policy_steps < 0:
        p.error(f'--max-policy-steps must be >= 0, got {args.max_policy_steps}')
    if args.planner != 'dpa' and (args.checkpoint is not None or args.random_init or args.eta is not None):
        p.error('--checkpoint, --random-init and --eta apply to --planner dpa only')
    if args.planner != 'rule' and args.explore != 0.0:
        p.error('--explore applies to --planner rule only (the DPA explores with --eta)')
    if not 0.0 <= args.explore <= 1.0:
        p.error(f'--explore must be in [0, 1], got {args.explore}')
    if args.explore_steps is not None and not 1 <= args.explore_steps[0] <= args.explore_steps[1]:
        p.error(f'--explore-steps needs 1 <= MIN <= MAX, got {args.explore_steps}')
    if args.eta is not None and not 0.0 <= args.eta <= 1.0:
        p.error(f'--eta must be in [0, 1], got {args.eta}')
    if args.checkpoint is not None and args.random_init:
        p.error('give --checkpoint PATH or --random-init, not both')
    if args.planner == 'dpa' and not args.random_init:
        if args.checkpoint is None:
            args.checkpoint = shipped_checkpoint()
            if not args.checkpoint.is_file():
                p.error(f'the shipped DPA checkpoint {args.checkpoint} is missing (run `make setup`, '
                        'or give --checkpoint PATH, --random-init or --planner rule)')
        elif not args.checkpoint.is_file():
            p.error(f'--checkpoint {args.checkpoint}: no such file')
        if args.camera_size is None:
            try:
                args.camera_size = list(checkpoint_image_size(args.checkpoint))
            except ValueError as exc:
                p.error(f'--checkpoint: {exc}')
    args.world_model_config = None
    if args.world_model is not None and not args.imagine:
        p.error('--world-model applies to --imagine only')
    if not 0 <= args.view_port <= 65535:
        p.error(f'--view-port must be in [0, 65535], got {args.view_port}')
    if args.imagine:
        try:
            args.world_model_config = world_model_config(args.world_model)
        except (OSError, ValueError, RuntimeError) as exc:   # missing, corrupt (CheckpointError), unreadable config
            p.error(f'--imagine: {exc}')
        if args.camera_size is None:   # no planner fixes the frame size: take the world model's
            args.camera_size = [args.world_model_config.image_width, args.world_model_config.image_height]
    return args


def world_model_config(path: Path | None):
    """The WorldModelConfig of the world model --imagine serves (``path``, else the shipped one the
    diffdreamer node loads by default), read as the node reads it (torch.load(weights_only=True))."""
    from i2d_world_model.checkpoint import read_checkpoint, stored_kind
    from i2d_world_model.diffdreamer_node import shipped_checkpoint

    where = Path(path) if path is not None else shipped_checkpoint()
    if not where.is_file():
        raise FileNotFoundError(f'world model {where} not found' + (
            '' if path is not None else ' (the shipped one: run `make setup`, or give --world-model PATH)'))
    return read_checkpoint(where, stored_kind(where))['config']   # any kind the node serves (the latent one too)


def planner_spec(args) -> NodeSpec:
    """The planner node of ``--planner``."""
    if args.planner == 'dpa':
        params: dict[str, object] = {'use_sim_time': True, 'replan_mode': 'status', 'seed': int(args.seed)}
        if args.eta is not None:   # else the node takes the checkpoint's recommendation
            params['eta'] = float(args.eta)
        if args.checkpoint is not None:
            params['checkpoint'] = str(Path(args.checkpoint).resolve())
        else:
            params['allow_random_init'] = True
        if args.camera_size:  # the actor must take the bridge's frames: a mismatch fails at start
            params['image_width'], params['image_height'] = args.camera_size
        return NodeSpec('i2d_policy', 'dpa_policy', parameters=params)
    params = {'use_sim_time': True}
    if args.explore > 0.0:
        params.update(explore_prob=float(args.explore), explore_seed=int(args.seed))
        if args.explore_steps is not None:
            params.update(explore_min_steps=int(args.explore_steps[0]), explore_max_steps=int(args.explore_steps[1]))
    return NodeSpec('i2d_policy', 'rule_planner', parameters=params)


def stack_specs(args) -> list[NodeSpec]:
    bridge = {'scenario': args.scenario, 'seed': args.seed, 'mode': args.mode,
              'use_sim_time': False}
    if args.camera_size:
        bridge['camera_width'], bridge['camera_height'] = args.camera_size
    if args.ticks_per_policy_step:
        bridge['ticks_per_policy_step'] = args.ticks_per_policy_step
    bridge['required_subscribers'] = required_subscribers(args)
    specs = [
        NodeSpec('i2d_sim_bridge', 'sim_bridge', parameters=bridge),
        planner_spec(args),
        NodeSpec('i2d_control', 'pid_follower',
                 parameters={'use_sim_time': True, 'lockstep': args.mode == 'lockstep'}),
    ]
    if getattr(args, 'imagine', False):
        wm: dict[str, object] = {}
        if args.world_model is not None:   # else the node serves the shipped world model
            wm['checkpoint'] = str(Path(args.world_model).resolve())
        specs.append(NodeSpec('i2d_world_model', 'diffdreamer', parameters=wm))
    if getattr(args, 'view', False):
        specs.append(view_spec(args))
    if args.record is not None:
        specs.append(NodeSpec('i2d_sim_bridge', 'bag_recorder', parameters={
            'output': str(args.record), 'storage': args.storage,
            'topics': list(args.record_topics)}))
    return specs


def view_spec(args) -> NodeSpec:
    """The live view of ``--view``; with ``--imagine`` it asks the world model about the current plan
    with that model's context length and frame size."""
    params: dict[str, object] = {'port': int(args.view_port)}
    wmc = getattr(args, 'world_model_config', None)
    if wmc is not None:
        params.update(imagine_context_frames=int(wmc.context_frames), imagine_width=int(wmc.image_width),
                      imagine_height=int(wmc.image_height), imagine_seed=int(args.seed))
    else:
        params['imagine_period'] = 0.0
    return NodeSpec('i2d_bringup', 'foxglove_view', parameters=params)


def expected_subscriptions(args) -> list[tuple[str, str]]:
    """(topic, subscribing node) pairs that must exist before the first episode starts."""
    pairs = [('cmd', 'sim_bridge'), ('plan', 'sim_bridge'), ('plan', 'pid_follower'),
             ('odom', 'pid_follower'), ('sim/status', 'pid_follower'),
             ('sim/status', 'drive'), ('odom', 'drive')]
    if getattr(args, 'planner', 'rule') == 'dpa':
        pairs += [('camera/image_raw', 'dpa_policy'), ('sim/status', 'dpa_policy')]
    else:
        pairs += [('sim/status', 'rule_planner'), ('sim/traffic', 'rule_planner')]
    if getattr(args, 'imagine', False) or getattr(args, 'video', False):
        # the frames and plans of imagined.png / the videos, from the first tick on
        pairs += [('camera/image_raw', 'drive'), ('plan', 'drive')]
    if not getattr(args, 'no_plot', False):
        pairs += [('sim/traffic', 'drive')]   # the traffic of the top-down pictures, from the first tick on
    if args.record is not None:
        pairs += [(t, 'bag_recorder') for t in args.record_topics]
    return pairs


def expected_publications(args) -> list[tuple[str, str]]:
    """(topic, publishing node) pairs of the lockstep loop: each tick waits on all of them."""
    planner = 'dpa_policy' if getattr(args, 'planner', 'rule') == 'dpa' else 'rule_planner'
    return [('odom', 'sim_bridge'), ('sim/status', 'sim_bridge'), ('plan', planner), ('cmd', 'pid_follower')]


BRIDGE_TOPICS = ('camera/image_raw', 'camera/camera_info', 'odom', 'sim/status', 'sim/traffic', 'clock')


def required_subscribers(args) -> list[str]:
    """'topic:count' of the bridge's topics: it starts no episode before they are all matched, so
    no node (the recorder included) misses the first tick."""
    counts: dict[str, int] = {}
    for topic, _node in expected_subscriptions(args):
        if topic in BRIDGE_TOPICS:
            counts[topic] = counts.get(topic, 0) + 1
    return [f'{t}:{n}' for t, n in sorted(counts.items())]


def plot_trajectories(path: Path, scenario: str, trajectories, results, road=None) -> None:
    """``trajectories.png``, the overview: every episode's odom path on the scenario's road (lane
    lines drawn by :mod:`i2d_sim_bridge.topdown`, the same module as ``evaluate``'s pictures), each
    end marked by its reason. ``trajectories``: ``(label, [(x, y), ...])`` per episode started, in
    the map frame; ``results``: the EpisodeResults of those that ended; ``road``: the scenario's
    RoadLines if built already. The traffic is in each episode's own picture (:func:`write_topdown`)."""
    import numpy as np
    from i2d_sim_bridge.topdown import RoadLines, draw_paths

    reasons = [r.end_reason for r in results] + [''] * max(0, len(trajectories) - len(results))
    paths = [(label, np.asarray(pts, dtype=np.float64).reshape(-1, 2), reason)
             for (label, pts), reason in zip(trajectories, reasons)]
    draw_paths(road if road is not None else RoadLines.from_scenario(scenario), paths,
               title=f'{scenario}: ego paths (odom)', out=path)


def planner_label(args) -> str:
    return 'DPA' if args.planner == 'dpa' else 'rule planner'


def write_topdown(client, args, roads: dict, path: Path, result, wait: float = 1.0) -> None:
    """``episode-<n>-topdown.png`` of the episode ``result`` ended (or cut short): what the client
    recorded (:meth:`~.drive_client.DriveClient.finish_topdown`, ``wait``: for the final tick's
    odom) drawn by :func:`i2d_sim_bridge.topdown.draw_topdown`; ``roads`` caches the scenario's
    RoadLines. A failure of the picture is reported and costs the run nothing else."""
    try:
        if args.scenario not in roads:
            from i2d_sim_bridge.topdown import RoadLines
            roads[args.scenario] = RoadLines.from_scenario(args.scenario)
        received = client.topdown.received
        trace = client.finish_topdown(result, roads[args.scenario], wait)
        if trace is None:
            print(f'drive: {path.name} not written: no odom received', file=sys.stderr, flush=True)
            return
        trace.meta['planner'] = planner_label(args)
        trace.draw(path)
    except Exception as exc:  # noqa: BLE001  (the metrics matter more than the picture)
        from rclpy.executors import ExternalShutdownException
        if isinstance(exc, ExternalShutdownException):   # a stop while waiting for the last odom
            raise
        print(f'drive: {path.name} not written: {type(exc).__name__}: {exc}', file=sys.stderr, flush=True)
        return
    print(f'drive: top-down picture in {path} ({len(trace.pose)} poses, {len(trace.snapshots)} traffic '
          f'instants kept of {received} received)', flush=True)



def _stopped(client, cause: str = '') -> tuple[object, int]:
    """A stop by SIGINT / SIGTERM: the episode cut short (kept as 'stopped'), the one stop line
    and the exit code 128 + signal."""
    partial = client.partial_result('stopped')
    so_far = '' if partial is None else (f' (episode so far: RC {100 * partial.route_completion:.1f}%, '
                                         f'return {partial.episode_return:.2f}, {partial.steps} ticks)')
    print(stop_line('drive', so_far + (f' [{cause}]' if cause else '')), file=sys.stderr, flush=True)
    return partial, exit_code(stop_signal() or signal.SIGINT)

def write_imagined(client, args, run_dir: Path, result) -> None:
    """``imagined.png`` / ``imagined.json`` of --imagine, through the diffdreamer node; a failure of
    the picture (not of a node) is reported and costs the run nothing else."""
    from .drive_client import imagine_end_of_episode

    wmc = args.world_model_config
    name = 'shipped world model' if args.world_model is None else f'world model {Path(args.world_model).name}'
    planner = planner_label(args)
    title = (f'{args.scenario} seed {result.seed}, {planner}: {name} ({wmc.image_width}x{wmc.image_height}, '
             f'P+1 = {wmc.context_frames}, H = {wmc.horizon}); episode end: {result.end_reason}')
    t0 = time.monotonic()
    try:
        summary = imagine_end_of_episode(client, run_dir, (wmc.image_height, wmc.image_width), wmc.past_frames,
                                         wmc.horizon, args.seed, title, planner_label=planner,
                                         timeout=args.connect_timeout)
    except (ValueError, TimeoutError, RuntimeError) as exc:
        if isinstance(exc, NodeDied):
            raise
        print(f'drive: imagined.png not written: {type(exc).__name__}: {exc}', file=sys.stderr)
        return
    failed = [r['label'] for r in summary['rows'] if 'error' in r]
    print(f'drive: imagined futures in {run_dir / "imagined.png"} ({len(summary["rows"])} imagine requests, '
          f'{time.monotonic() - t0:.1f} s' + (f'; failed: {failed}' if failed else '') + ')', flush=True)


def write_video(client, video, path: Path) -> None:
    """``--video``: the episode just ended as a video; a failure of the video costs the run nothing else."""
    deadline = time.monotonic() + 1.0   # the final tick's frame may still be in flight
    while not video.steps.has_final() and time.monotonic() < deadline:
        client._spin(0.05)
    try:
        written = video.write(path)
    except Exception as exc:  # noqa: BLE001  (the metrics matter more than the video)
        print(f'drive: {path.name} not written: {type(exc).__name__}: {exc}', file=sys.stderr)
        return
    print(f'drive: video in {written}' if written else f'drive: {path.name} not written: no camera frame received',
          flush=True)


@entry_point('drive')
def main(argv=None) -> int:
    args = parse_args(argv)
    domain = args.domain_id if args.domain_id is not None else free_domain_id()
    apply_to_process(domain)
    run_dir = args.run_dir or Path('runs') / f'drive-{_dt.datetime.now():%Y%m%d-%H%M%S}'
    run_dir.mkdir(parents=True, exist_ok=True)
    if args.record is not None and Path(args.record).exists():
        print(f'drive: {args.record} exists; choose a new --record path', file=sys.stderr)
        return 2

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from .drive_client import DriveClient, GraphTimeout, LockstepStall

    stack = Stack(stack_specs(args), ros_environment(domain), run_dir / 'logs')
    print(f'drive: ROS_DOMAIN_ID={domain}, logs in {run_dir / "logs"}', flush=True)
    if args.view:
        print(f'drive: live view on ws://127.0.0.1:{args.view_port} (Foxglove app: Open connection, '
              'then import docs/foxglove/i2d_layout.json)', flush=True)
    try:
        stack.start()
        rclpy.init()
        wmc = args.world_model_config
        client = DriveClient(stack, keep_steps=0 if wmc is None else wmc.past_frames + 1 + wmc.horizon,
                             topdown=not args.no_plot)
        client.watch_stalls(args.stall_timeout, args.mode == 'lockstep')
        video = None
        if args.video:
            from .drive_client import QOS
            from .episode_video import EpisodeVideo
            video = EpisodeVideo(client, QOS)
    except BaseException:   # a signal (or an error) while starting: no node is left behind
        rclpy.try_shutdown()
        stack.stop()
        raise
    code = 0
    results = []
    partial = None   # the episode a stop or a stall cut short
    interrupted = []  # episodes a dead node cut short before it was restarted (--respawn)
    respawned: dict[str, int] = {}
    tpps = args.ticks_per_policy_step or DEFAULT_TICKS_PER_POLICY_STEP
    driven_steps = 0
    roads: dict = {}   # the scenario's road, for the top-down pictures
    try:
        t0 = time.monotonic()
        client.wait_connected(expected_subscriptions(args), args.connect_timeout,
                              publications=expected_publications(args))
        print(f'drive: graph connected in {time.monotonic() - t0:.1f} s', flush=True)
        for i, seed in enumerate(episode_seeds(args)):
            try:
                result = client.run_episode(args.scenario, seed, args.episode_timeout,
                                            progress=not args.quiet)
            except NodeDied as exc:
                respawned[exc.name] = respawned.get(exc.name, 0) + 1
                if respawned[exc.name] > args.respawn:
                    raise
                cut = client.partial_result('node_died')
                client.current = None
                if cut is not None:
                    interrupted.append(cut)
                print(f'drive: {exc.name} exited with code {exc.returncode} in episode {i + 1} '
                      f'(seed {seed}); restarting it ({respawned[exc.name]} of {args.respawn})', flush=True)
                # a killed node's endpoints stay in the graph until its DDS lease runs out: only
                # the new process's own endpoints show that it rejoined
                topics = {t for t, _ in expected_subscriptions(args) + expected_publications(args)}
                stale = client.endpoint_gids(exc.name, topics)
                stack.restart(exc.name)
                t0 = time.monotonic()
                client.wait_connected(expected_subscriptions(args), args.connect_timeout,
                                      publications=expected_publications(args), stale_gids=stale, settle=1.0)
                print(f'drive: {exc.name} rejoined the graph in {time.monotonic() - t0:.1f} s; '
                      f'episode {i + 1} is not counted, the next one runs', flush=True)
                continue
            results.append(result)
            print(f'episode {i + 1}/{args.episodes}: {args.scenario} seed {seed}: '
                  f'RC {100 * result.route_completion:.1f}% infractions {result.infractions} '
                  f'return {result.episode_return:.2f} end {result.end_reason} '
                  f'({result.steps} ticks in {result.wall_time:.1f} s, '
                  f'{result.sim_time / max(result.wall_time, 1e-9):.1f}x real time, '
                  f'lockstep timeouts {result.lockstep_timeouts})', flush=True)
            driven_steps += policy_steps(result.steps, tpps)
            if video is not None:
                write_video(client, video, run_dir / f'episode-{i + 1}.mp4')
            if not args.no_plot:
                write_topdown(client, args, roads, run_dir / f'episode-{i + 1}-topdown.png', result)
            if 0 < args.max_policy_steps <= driven_steps and i + 1 < args.episodes:
                print(f'drive: {driven_steps} policy steps driven (--max-policy-steps {args.max_policy_steps}): '
                      f'no further episode', flush=True)
                break
        if wmc is not None and results:
            write_imagined(client, args, run_dir, results[-1])
    except (KeyboardInterrupt, ExternalShutdownException):
        # Ctrl-C / SIGTERM: rclpy's signal handler shuts the context down, so a spin raises
        # ExternalShutdownException or the entry point's StopSignal; both are a normal stop.
        partial, code = _stopped(client)
    except LockstepStall as exc:
        partial = client.partial_result('stalled')
        print(f'drive: {exc}', file=sys.stderr, flush=True)
        code = 1
    except NodeDied as exc:   # the episode it cut short is kept, as after a stop or a stall
        partial = client.partial_result('node_died')
        print(f'drive: {exc}', file=sys.stderr, flush=True)
        code = 1
    except (GraphTimeout, TimeoutError, RuntimeError) as exc:
        if stop_signal() is not None:
            # the signal came while rclpy was inside a pybind11 call: the entry point's StopSignal,
            # raised there, comes out as pybind11's RuntimeError ("Unable to convert call
            # argument ..."); it is the same stop
            partial, code = _stopped(client, f'{type(exc).__name__} on the way down: {exc}')
        else:
            print(f'drive: {exc}', file=sys.stderr)
            code = 1
    finally:
        client.destroy_node()
        rclpy.try_shutdown()
        codes = stack.stop(last=('bag_recorder',), drain=2.0)
        if stack.interrupted:  # Ctrl-C during the shutdown: every node is stopped all the same
            print('drive: a second signal while stopping the nodes: the rest were killed', file=sys.stderr)
            code = exit_code(stop_signal() or signal.SIGINT)
        bad = {n: c for n, c in codes.items() if c not in (0, -2, -9, -15, 130, 143, None)}
        if bad and code == 0:
            print(f'drive: nodes exited uncleanly: {bad}', file=sys.stderr)
    if results or partial is not None or interrupted:
        from i2d_sim_bridge.metrics import format_table, summarize
        summary = summarize(results) if results else {}
        print(format_table(results + ([partial] if partial is not None else [])))
        if partial is not None:
            print(f'(the last row: the episode {partial.end_reason} after {partial.steps} ticks, not in the summary)')
        if summary:
            print('summary: ' + ', '.join(f'{k} {v:.2f}' if isinstance(v, float) else f'{k} {v}'
                                          for k, v in summary.items()))
        (run_dir / 'metrics.json').write_text(json.dumps(
            {'summary': summary, 'episodes': [r.as_dict() for r in results],
             'partial': None if partial is None else partial.as_dict(),
             'interrupted': [r.as_dict() for r in interrupted], 'respawned': respawned,
             'ticks_per_policy_step': tpps, 'policy_steps': driven_steps,
             'args': {k: str(v) for k, v in vars(args).items()}}, indent=2))
        if not args.no_plot:
            try:
                plot_trajectories(run_dir / 'trajectories.png', args.scenario, client.trajectories,
                                  results + ([partial] if partial is not None else []), roads.get(args.scenario))
            except Exception as exc:  # the picture must never cost the run its metrics
                print(f'drive: top-down picture failed ({type(exc).__name__}: {exc}); plain plot instead',
                      file=sys.stderr)
                client.plot_trajectories(run_dir / 'trajectories.png')
            held = client.topdown.trace if client.topdown is not None else None
            if held is not None:   # the episode cut short (or one a stop came while drawing)
                n = held.meta.get('episode')
                ended = {len(results): results[-1] if results else None, len(results) + 1: partial}.get(n)
                if ended is not None:   # (the node is destroyed by now: what it received is all there is)
                    write_topdown(client, args, roads, run_dir / f'episode-{n}-topdown.png', ended, wait=0.0)
        print(f'drive: metrics in {run_dir / "metrics.json"}')
    if args.record is not None and code == 0:
        print(f'drive: bag in {args.record}')
    return code


if __name__ == '__main__':
    raise SystemExit(main())
