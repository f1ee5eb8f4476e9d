"""rig_sim and driver_bench tools: files, header, ground truth and the last-line JSON."""

import json

import numpy as np
import pytest

from evspec_driver.core.evt3 import decode_evt3
from evspec_driver.tools import driver_bench, rig_sim

HEADER_LINES = ('% evt 3.0', '% format EVT3;height=480;width=640', '% geometry 640x480',
                '% plugin_name evspec_virtual_rig', '% end')


def _read_raw(path):
    data = path.read_bytes()
    lines, pos = [], 0
    while data.startswith(b'%', pos):
        end = data.index(b'\n', pos)
        lines.append(data[pos:end].decode('ascii'))
        pos = end + 1
    events, triggers, stats = decode_evt3(data[pos:], 640, 480)
    return lines, events, triggers, stats


def _last_json(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def test_rig_sim_writes_evt3_raw_and_ground_truth(tmp_path, capsys):
    out = tmp_path / 'run'
    rc = rig_sim.main(['--scene', 'plane', '--rig', 'portable', '--frames', '3', '--out',
                       str(out), '--roi', '300,200,40,30', '--seed', '2', '--no-progress'])
    assert rc == 0
    summary = _last_json(capsys)
    assert summary['frames'] == 3 and summary['out'] == str(out)
    lines, events, triggers, stats = _read_raw(out / 'events.raw')
    for line in HEADER_LINES:
        assert line in lines
    assert lines[-1] == '% end'
    assert events.size == summary['events'] > 0.8 * 3 * 40 * 30
    assert triggers['t'].tolist() == [0, 16667, 33334] and set(triggers['p']) == {1}
    assert not stats.problems() and np.all(np.diff(events['t']) >= 0)

    gt = np.load(out / 'ground_truth.npz')
    for key in ('depth', 'label', 'material_id', 'reflectance', 'lit', 'projector_line',
                'projector_sample', 'photocurrent_pa', 'expected_time_us', 'frame_start_us'):
        assert key in gt.files, key
    assert gt['depth'].shape == (480, 640) and gt['reflectance'].shape == (480, 640, 3)
    assert np.nanmax(np.abs(gt['depth'] - 0.6)) < 1e-4
    assert gt['frame_start_us'].tolist() == [0, 16667, 33334]
    meta = json.loads((out / 'ground_truth.json').read_text())
    assert meta['scene'] == 'plane' and meta['rig'] == 'portable' and meta['seed'] == 2
    assert meta['frames'] == 3 and meta['band_names'] == ['R', 'G', 'B']
    assert meta['event_counts']['events'] == events.size
    assert meta['biases']['bias_diff_on'] == 384


def test_rig_sim_flash_band_bias_and_schedule(tmp_path, capsys):
    out = tmp_path / 'flash'
    rc = rig_sim.main(['--scene', 'color_chart', '--rig', 'portable', '--frames', '3',
                       '--out', str(out), '--roi', '250,220,80,40', '--mode', 'flash',
                       '--band', 'red', '--bias', 'bias_diff_on=450',
                       '--at', '2:bias_diff_on=1800', '--ambient-lux', '500',
                       '--switch', 'background_activity=0', '--no-progress'])
    assert rc == 0
    _last_json(capsys)
    meta = json.loads((out / 'ground_truth.json').read_text())
    detail = meta['frames_detail']
    assert [f['projector']['mode'] for f in detail] == ['FLASH'] * 3
    assert detail[0]['projector']['band'] == 'R' and meta['ambient_lux'] == 500
    assert [f['biases']['bias_diff_on'] for f in detail] == [450, 450, 1800]
    assert detail[0]['on'] > 1000 and detail[2]['on'] == 0


def test_rig_sim_rejects_bad_settings(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        rig_sim.main(['--scene', 'plane', '--frames', '1', '--out', str(tmp_path / 'x'),
                      '--bias', 'bias_diff_on=100', '--no-progress'])
    assert exc.value.code == 2
    assert 'bias_diff_on' in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        rig_sim.main(['--scene', 'plane', '--rig', 'lab', '--frames', '1', '--out',
                      str(tmp_path / 'y'), '--band', 'green', '--no-progress'])
    assert exc.value.code == 2


def test_driver_bench_prints_the_keys(capsys):
    rc = driver_bench.main(['--skip-codec', '--frames', '2', '--warmup', '1',
                            '--numpy-frames', '0', '--extra-scenes', '', '--scene',
                            'color_chart'])
    assert rc == 0
    result = _last_json(capsys)
    for key in ('evt3_decode_mev_s', 'evt3_encode_mev_s', 'rig_frame_ms', 'rig_frame_ms_p95',
                'events_per_frame', 'render_ms', 'physics'):
        assert key in result, key
    assert result['rig_frame_ms'] > 0 and result['events_per_frame'] > 1e5
    assert result['physics']['biases']['bias_diff_on'] == 384
