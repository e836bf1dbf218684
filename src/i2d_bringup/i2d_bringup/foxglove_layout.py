"""The Foxglove app layout of the live view (``docs/foxglove/i2d_layout.json``), built with
foxglove-sdk's own layout types so that it names exactly the channels ``foxglove_view`` serves.

    python -m i2d_bringup.foxglove_layout [--write docs/foxglove/i2d_layout.json]

Left: the camera with the plan, the imagined futures under it. Middle: the top-down scene,
following ``base_link`` from above. Right: the reward terms, the route and the return, the plan's
first dY against the yaw-rate command, and the latest status as a message.
tests/bringup/test_foxglove_view.py checks that the shipped file is this function's output.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from i2d_common.graceful_stop import entry_point

from . import foxglove_view as fv

LAYOUT_FILE = Path('docs/foxglove/i2d_layout.json')


def layout():
    import foxglove.layouts as fl

    def image(topic: str, title: str):
        return fl.ImagePanel(title=title, config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=topic)))

    def plot(title: str, *series: tuple[str, str]):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=path, label=label) for path, label in series], show_legend=True))

    status = fv.STATUS
    scene = fl.ThreeDeePanel(title='top-down (map)', config=fl.ThreeDeeConfig(
        follow_tf='base_link', follow_mode='follow-position',
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=45.0, phi=0.0, theta_offset=90.0),
        topics={fv.SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    return fl.Layout(content=fl.SplitContainer(direction='row', items=[
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction='column', items=[
            fl.SplitItem(proportion=3, content=image(fv.CAMERA, 'camera + plan')),
            fl.SplitItem(proportion=1, content=image(fv.IMAGINED, 'imagined futures of the plan')),
        ])),
        fl.SplitItem(proportion=1, content=scene),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction='column', items=[
            fl.SplitItem(content=plot('reward terms', (f'{status}.reward', 'reward'),
                                      (f'{status}.reward_progress', 'progress'),
                                      (f'{status}.reward_lateral', 'lateral |dY|'),
                                      (f'{status}.reward_collision', 'collision'))),
            fl.SplitItem(content=plot('route and return', (f'{status}.route_completion', 'route completion'),
                                      (f'{status}.episode_return', 'episode return'))),
            fl.SplitItem(content=plot('plan and command', (f'{fv.PLAN}.dy0', 'plan dY0 (m)'),
                                      (f'{fv.CMD}.yaw_rate', 'cmd yaw rate (rad/s)'),
                                      (f'{status}.lane_offset', 'lane offset (m)'))),
            fl.SplitItem(content=fl.RawMessagesPanel(title='status', config=fl.RawMessagesConfig(topic_path=status))),
        ])),
    ]))


def layout_json() -> str:
    """The layout file's text (indented, one trailing newline)."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + '\n'


@entry_point('foxglove_layout')
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--write', type=Path, default=None, metavar='FILE', help=f'write it (e.g. {LAYOUT_FILE})')
    args = p.parse_args(argv)
    text = layout_json()
    if args.write is None:
        print(text, end='')
    else:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(text)
        print(f'foxglove_layout: {args.write}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
