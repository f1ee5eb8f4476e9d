"""Smoke tests of the tools (quick modes): each prints one JSON object as its last line."""

import json
from pathlib import Path

import numpy as np
import pytest


def last_json(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


@pytest.fixture(scope='module')
def recording(tmp_path_factory):
    """Record 2 frames of the plane (RAW + bag) with the driver's rig_sim."""
    from evspec_driver.tools import rig_sim
    out = tmp_path_factory.mktemp('rec')
    assert rig_sim.main(['--scene', 'plane', '--rig', 'portable', '--frames', '2',
                         '--out', str(out), '--bag', str(out / 'bag'), '--no-progress',
                         '--roi', '200,150,240,180']) == 0
    return out


@pytest.mark.parametrize('source', ['events.raw', 'bag'])
def test_depth_offline(recording, tmp_path, capsys, source):
    from evspec_depth.tools import depth_offline
    out = tmp_path / 'depth'
    assert depth_offline.main(['--input', str(recording / source), '--out', str(out)]) == 0
    payload = last_json(capsys)
    assert payload['scans'] == 2 and payload['out'] == str(out)
    depth = np.load(out / 'depth_0001.npy')
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    truth = np.load(recording / 'ground_truth.npz')['depth']
    have = np.isfinite(depth)
    assert have.sum() > 0.98 * 240 * 180
    assert np.sqrt(np.mean((depth[have] - truth[have]) ** 2)) < 0.002
    assert (out / 'depth_0001.png').stat().st_size > 100
    from evspec_depth.core.io import read_ply
    assert read_ply(out / 'depth_0001.ply').shape == (have.sum(), 3)


CANOPY_BAG = Path(__file__).resolve().parents[2] / 'bags' / 'masoala_canopy'


@pytest.mark.skipif(not (CANOPY_BAG / 'metadata.yaml').exists(),
                    reason='bags/masoala_canopy not generated (python bags/generate_bags.py)')
def test_depth_offline_scores_a_bag_against_its_ground_truth(tmp_path, capsys):
    from evspec_depth.tools import depth_offline
    args = ['--input', str(CANOPY_BAG), '--out', str(tmp_path), '--no-png', '--no-ply',
            '--max-scans', '2']
    scores = {}
    for reflectance_max in ('1.0', '0.15'):
        assert depth_offline.main(args + ['--reflectance-max', reflectance_max]) == 0
        scores[reflectance_max] = last_json(capsys)['vs_ground_truth']
    for s in scores.values():
        assert 0.8 < s['fill_rate'] < 0.95 and s['pixels'] > 100_000
    # the canopy prior (brightest canopy surface at 638 nm) pulls the leaves onto their line
    assert scores['0.15']['median_abs_cm'] < 0.7 * scores['1.0']['median_abs_cm']
    assert scores['0.15']['within_1cm'] > scores['1.0']['within_1cm'] + 0.1


def test_tool_flags_switch_the_envelope_and_the_layer_split_off():
    import argparse

    from evspec_depth.tools.common import add_depth_options, depth_config
    parser = argparse.ArgumentParser()
    add_depth_options(parser)
    default = depth_config(parser.parse_args([]))
    assert default.envelope and default.layer_split and default.envelope_near
    assert default.envelope_surface_gate
    gate_off = depth_config(parser.parse_args(['--no-envelope-surface-gate']))
    assert gate_off.envelope and gate_off.envelope_near and not gate_off.envelope_surface_gate
    assert default.envelope_edge_screen and gate_off.envelope_edge_screen
    assert not depth_config(parser.parse_args(['--no-envelope-edge-screen'])).envelope_edge_screen
    assert default.envelope_passes == 2
    assert (default.refine_lateral_px, default.refine_lateral_lines) == (3, 1.5)
    lateral = depth_config(parser.parse_args(['--refine-lateral-px', '0',
                                              '--refine-lateral-lines', '2.0']))
    assert (lateral.refine_lateral_px, lateral.refine_lateral_lines) == (0, 2.0)
    assert depth_config(parser.parse_args(['--envelope-passes', '3'])).envelope_passes == 3
    off = depth_config(parser.parse_args(['--no-envelope', '--no-layer-split']))
    assert not off.envelope and not off.layer_split and off.refine
    near_off = depth_config(parser.parse_args(['--no-envelope-near', '--no-layer-extend']))
    assert near_off.envelope and not near_off.envelope_near
    assert near_off.layer_split and not near_off.layer_extend and default.layer_extend


def test_pixel_depth_errors_counts_fill_and_errors_on_the_mask():
    from evspec_depth.core.metrics import pixel_depth_errors
    truth = np.full((4, 5), 1.0)
    truth[0, 0] = np.nan                          # no truth: not evaluated
    depth = truth + 0.005
    depth[1, :] = np.nan                          # 5 unfilled
    depth[2, 0] = 1.03                            # one 3 cm error
    mask = np.ones((4, 5), bool)
    mask[3, :] = False
    out = pixel_depth_errors(depth, truth, mask)
    assert out['pixels'] == 9 and out['fill_rate'] == pytest.approx(9 / 14)
    assert out['median_abs_cm'] == pytest.approx(0.5)
    assert out['within_1cm'] == pytest.approx(8 / 9)
    assert out['rmse_cm'] == pytest.approx(100 * np.sqrt((8 * 0.005 ** 2 + 0.03 ** 2) / 9))
    empty = pixel_depth_errors(np.full((4, 5), np.nan), truth, mask)
    assert empty['pixels'] == 0 and empty['fill_rate'] == 0.0 and empty['rmse_cm'] is None


def test_depth_offline_refuses_a_calibration_of_another_size(recording, tmp_path, capsys):
    from evspec_depth.tools import depth_offline
    from evspec_driver.core import calibration as cal
    from dataclasses import replace
    c = cal.load_calibration('portable')
    small = replace(c, camera=replace(c.camera, width=320, height=240, cx=159.5, cy=119.5))
    path = cal.save_calibration(small, tmp_path / 'small.yaml')
    rc = depth_offline.main(['--calib', str(path), '--input', str(recording / 'events.raw'),
                             '--out', str(tmp_path / 'x')])
    assert rc == 2 and '320x240' in capsys.readouterr().err


def test_depth_eval_quick(tmp_path, capsys):
    from evspec_depth.tools import depth_eval
    assert depth_eval.main(['--quick', '--out', str(tmp_path)]) == 0
    payload = last_json(capsys)
    rows = payload['scenes']
    assert [(r['name'], r['distance_m'], r['ambient']) for r in rows] == \
        [('plane', 0.5, 'low'), ('wire_globe', 0.5, 'low')]
    keys = ('rmse_cm', 'chamfer_cm', 'rmse_unaligned_cm', 'fill_rate', 'wire_completeness')
    for r in rows:
        assert all(k in r and k in r['baseline'] for k in keys)
        assert r['rmse_cm'] < 0.3 and r['fill_rate'] > 0.95
    assert rows[1]['wire_completeness'] > 0.8
    assert rows[1]['wire_completeness'] > rows[1]['baseline']['wire_completeness']
    assert 'Table I' in (tmp_path / 'depth_eval.md').read_text()


def test_depth_eval_rows_are_means_over_seeds(tmp_path, capsys):
    from evspec_depth.tools import depth_eval
    assert depth_eval.main(['--scenes', 'branch', '--distances', '0.5', '--ambient', 'low',
                            '--seeds', '0', '1', '--no-baseline', '--out',
                            str(tmp_path)]) == 0
    payload = last_json(capsys)
    row, = payload['scenes']
    assert row['seeds'] == [0, 1] and payload['seeds'] == [0, 1]
    per_seed = row['per_seed']['rmse_cm']
    assert len(per_seed) == 2 and per_seed[0] != per_seed[1]     # two different branches
    assert row['rmse_cm'] == pytest.approx(np.mean(per_seed))
    assert row['fill_rate'] == pytest.approx(np.mean(row['per_seed']['fill_rate']))
    low = payload['summary']['low']
    assert low['rmse_cm_max'] == pytest.approx(row['rmse_cm'])
    assert low['rmse_cm_max_single_seed'] == pytest.approx(max(per_seed))
    assert 'mean of 2 seeds' in (tmp_path / 'depth_eval.md').read_text()


def test_depth_bench_quick(capsys):
    from evspec_depth.tools import depth_bench
    assert depth_bench.main(['--quick']) == 0
    payload = last_json(capsys)
    for key in ('median_ms', 'p95_ms', 'with_decode_median_ms', 'events_per_scan',
                'decode_median_ms', 'with_messages_median_ms'):
        assert payload[key] > 0
    assert payload['decode_median_ms'] < payload['with_decode_median_ms'] < \
        payload['with_messages_median_ms']
    assert payload['events_per_scan'] > 250_000 and payload['fill_rate'] > 0.99


def test_depth_bench_gives_the_live_node_the_timed_pipeline_options():
    from evspec_depth.core.pipeline import DepthConfig
    from evspec_depth.tools.depth_bench import node_overrides
    values = {p.name: p.value for p in node_overrides(DepthConfig(envelope=False,
                                                                  reflectance_max=0.15))}
    assert values['envelope'] is False and values['reflectance_max'] == 0.15
    assert values['layer_split'] is True and values['time_statistic'] == 'first'
    assert node_overrides(None) == []


def test_depth_bench_live_part_on_a_replayed_bag(ros_domain_id):
    # driver_node replays a 4-scan recording of the plane (looped) in its own process;
    # depth_node publishes depth for it on this test's private, loopback-only domain
    from evspec_depth.core.pipeline import DepthConfig
    from evspec_depth.tools.depth_bench import live_latency
    out = live_latency('plane', 0.6, 2.0, rate=0.25, config=DepthConfig(envelope=False),
                       source='bag', bag_frames=4, domain_id=ros_domain_id)
    assert out['live_source'] == 'bag'
    # restamped as published: receive − stamp is scan end → depth image, as live
    assert 0 < out['latency_ms'] < 5000
    assert out['scans_per_s'] > 0 and out['node_latency_median_ms'] > 0


def test_depth_calibrate_sim(tmp_path, capsys):
    from evspec_depth.tools import depth_calibrate
    from evspec_driver.core.calibration import load_calibration
    out = tmp_path / 'rig.yaml'
    assert depth_calibrate.main(['--sim', '--sim-law', '6', '2.5', '--distances', '0.5', '1.0',
                                 '--powers', '1', '0.25', '--roi', '280', '200', '80', '80',
                                 '--out', str(out)]) == 0
    payload = last_json(capsys)
    assert payload['latency_coeffs'][0] == pytest.approx(2.5, rel=0.08)
    tm = load_calibration(out).scan.time_map
    assert tm.latency_coeffs == tuple(payload['latency_coeffs'])


def test_depth_report(tmp_path, capsys):
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Header

    from evspec_depth import conversions as conv
    from evspec_depth.core.geometry import build_geometry
    from evspec_depth.tools import depth_report
    from evspec_driver.core.bags import BagWriter
    from evspec_driver.core.calibration import load_calibration
    from evspec_driver.core.scenes import make_scene
    calib = load_calibration('portable')
    g = build_geometry(calib)
    truth = make_scene('plane', distance_m=0.9).render(calib).depth
    noisy = (truth + np.random.default_rng(0).normal(0, 0.002, truth.shape)).astype(np.float32)
    noisy[:10] = np.nan
    header = Header(stamp=Time(sec=3), frame_id='evspec_camera_optical_frame')
    bag = tmp_path / 'bag'
    with BagWriter(bag) as writer:
        writer.add_topic('/depth/image', 'sensor_msgs/msg/Image')
        writer.add_topic('/depth/points', 'sensor_msgs/msg/PointCloud2')
        writer.write('/depth/image', 3_000_000_000,
                     serialize_message(conv.depth_image_msg(noisy, header)))
        writer.write('/depth/points', 3_000_000_000, serialize_message(
            conv.pointcloud_msg(noisy, g.ray_x, g.ray_y, header)))
    out = tmp_path / 'report'
    assert depth_report.main(['--bag', str(bag), '--out', str(out), '--scene', 'plane',
                              '--distance-m', '0.9']) == 0
    payload = last_json(capsys)
    assert payload['rmse_cm'] == pytest.approx(0.2, abs=0.02)
    assert payload['fill_rate'] == pytest.approx(470 / 480, abs=0.002)
    assert (out / 'depth.png').is_file() and (out / 'cloud.ply').is_file()
