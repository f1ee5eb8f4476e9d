"""The whole job (`make demo`): real nodes on real DDS, outputs on disk, scores in summary.json."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SAMPLE_BAG = ROOT / 'bags' / 'masoala_canopy'


def _demo(tmp_path, ros_env, *args, timeout=420):
    command = [sys.executable, '-P', '-m', 'evspec_segmentation.tools.demo', '--out',
               str(tmp_path), '--domain-id', ros_env['ROS_DOMAIN_ID'], *args]
    result = subprocess.run(command, env=ros_env, capture_output=True, text=True,
                            timeout=timeout)
    lines = result.stdout.strip().splitlines()
    summary = json.loads(lines[-1]) if lines and lines[-1].startswith('{') else None
    assert result.returncode == 0 and summary is not None, \
        result.stdout[-4000:] + result.stderr[-4000:]
    assert (tmp_path / 'summary.json').exists()
    return summary


def test_chart_phase_sweeps_the_live_rig_and_scores_the_chart(tmp_path, ros_env):
    summary = _demo(tmp_path, ros_env, '--phases', 'chart', '--scans', '3', '--steps', '8',
                    '--flashes', '1')
    chart = summary['phases']['chart']
    assert chart['ok'] and chart['sweep_result']['error_code'] == 0
    for name in ('depth.png', 'rgb.png', 'cloud.ply'):
        assert (tmp_path / 'chart' / name).stat().st_size > 1000, name
    assert chart['outputs']['cloud_coloured']
    depth = chart['depth_vs_ground_truth']
    assert depth['fill_rate'] > 0.9 and depth['rmse_cm'] < 2.0       # flat chart at 0.6 m
    delta_e = chart['chart_delta_e']
    assert 0 < delta_e['curve'] < 25                                   # 8 steps x 1 flash
    topics = chart['output_bag_topics']
    assert topics['/spectral/cube'] == 1 and topics['/depth/image'] >= 3


def test_unknown_phase_and_missing_bag_are_refused(tmp_path, ros_env):
    command = [sys.executable, '-P', '-m', 'evspec_segmentation.tools.demo', '--out',
               str(tmp_path), '--domain-id', ros_env['ROS_DOMAIN_ID']]
    bad = subprocess.run(command + ['--phases', 'nope'], env=ros_env, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and 'unknown phase' in bad.stderr
    missing = subprocess.run(command + ['--phases', 'canopy', '--bag', str(tmp_path / 'none')],
                             env=ros_env, capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and 'not a rosbag2 folder' in missing.stderr


@pytest.mark.skipif(not (SAMPLE_BAG / 'metadata.yaml').exists(),
                    reason='bags/masoala_canopy not generated (python bags/generate_bags.py)')
def test_canopy_phase_replays_the_sample_bag_through_all_four_nodes(tmp_path, ros_env):
    summary = _demo(tmp_path, ros_env, '--phases', 'canopy')
    canopy = summary['phases']['canopy']
    assert canopy['ok'], canopy.get('error')
    for name in ('depth.png', 'rgb.png', 'overlay.png', 'labels.png', 'cloud.ply'):
        assert (tmp_path / name).stat().st_size > 1000, name
    assert canopy['depth_vs_ground_truth']['fill_rate'] > 0.3
    iou = canopy['segmentation_iou']
    assert iou['leaf'] > 0.5 and iou['background'] > 0.5
    topics = canopy['output_bag_topics']
    assert topics['/segmentation/labels'] >= 1 and topics['/depth/points'] >= 1
    # every recorded scan, the one after the sweep too (bags/masoala_canopy/README.md)
    assert canopy['rates']['depth_images'] == 7, canopy['nodes']['evspec_depth']


class _Diagnostics:
    def __init__(self, values):
        self.values = values

    def diag(self, node, key, default=None):
        return self.values.get(node, {}).get(key, default)


def test_the_demo_waits_until_the_depth_node_took_in_every_published_packet():
    from evspec_segmentation.tools.demo import depth_caught_up
    driver = {'published_packets': '2981'}
    depth = {'packets': '2975', 'lost_packets': '2', 'bad_packets': '0',
             'geometry_mismatch': '0', 'intake_backlog_packets': '0'}
    assert not depth_caught_up(_Diagnostics({'evspec_driver': driver, 'evspec_depth': depth}))
    depth['lost_packets'] = '6'            # received + lost reach the published count
    assert depth_caught_up(_Diagnostics({'evspec_driver': driver, 'evspec_depth': depth}))
    depth['intake_backlog_packets'] = '40'           # taken in, not yet through the intake
    assert not depth_caught_up(_Diagnostics({'evspec_driver': driver, 'evspec_depth': depth}))
    depth['intake_backlog_packets'] = '0'
    assert not depth_caught_up(_Diagnostics({'evspec_depth': depth}))     # no driver report
    assert not depth_caught_up(_Diagnostics({'evspec_driver': driver}))
