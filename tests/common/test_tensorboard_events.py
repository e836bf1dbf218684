"""i2d_common.tensorboard_events: the trainers' writer, on by default, and a clear error without tensorboard."""
import sys

import numpy as np
import pytest

from i2d_common.tensorboard_events import TB_DIR, add_image, add_scalars, open_writer
from tb_check import read_tb


def test_the_writer_keeps_finite_numbers_and_images(tmp_path):
    writer = open_writer(tmp_path)
    add_scalars(writer, {'step': 3, 'loss': 0.5, 'count': np.int64(2), 'note': 'text', 'empty': '',
                         'nan': float('nan'), 'flag': True}, 7, prefix='train/', skip=('step',))
    add_image(writer, 'frames', np.zeros((4, 6, 3), np.uint8), 7)
    writer.close()
    tb = read_tb(tmp_path / TB_DIR)
    assert len(tb.files) == 1
    assert tb.scalars == {'train/loss': [(7, 0.5)], 'train/count': [(7, 2.0)]}
    assert tb.images == {'frames': [(7, 6, 4)]}


def test_off_writes_nothing_and_the_helpers_take_no_writer(tmp_path):
    assert open_writer(tmp_path, enabled=False) is None
    add_scalars(None, {'loss': 1.0}, 0)
    add_image(None, 'frames', np.zeros((2, 2, 3), np.uint8), 0)
    assert not (tmp_path / TB_DIR).exists()


def test_asked_for_without_tensorboard_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, 'torch.utils.tensorboard', None)   # as if tensorboard were not installed
    with pytest.raises(ValueError, match=r'train_x: TensorBoard events are written by default, but tensorboard '
                                         r'does not import .*--no-tensorboard'):
        open_writer(tmp_path, error=ValueError, who='train_x')
    assert open_writer(tmp_path, enabled=False) is None and not (tmp_path / TB_DIR).exists()


def test_a_fresh_run_starts_its_events_anew_and_a_resumed_one_adds_to_them(tmp_path):
    for fresh in (True, False):
        writer = open_writer(tmp_path, fresh=fresh)
        add_scalars(writer, {'loss': 1.0}, 1)
        writer.close()
    assert len(read_tb(tmp_path / TB_DIR).files) == 2
    writer = open_writer(tmp_path, fresh=True)
    writer.close()
    assert len(read_tb(tmp_path / TB_DIR).files) == 1
