"""The main job so far: `make demo` runs real nodes on real DDS and records a lossless bag."""

import json
import subprocess
import sys


def test_demo_records_the_live_rig_without_loss(tmp_path, ros_env):
    result = subprocess.run([sys.executable, '-m', 'evspec_driver.tools.demo', '--seconds', '2',
                             '--out', str(tmp_path), '--domain-id', ros_env['ROS_DOMAIN_ID']],
                            env=ros_env, capture_output=True, text=True, timeout=180)
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    recorded = summary['recorded']
    assert recorded['events'] > 1_000_000 and recorded['packets_lost_seq_gaps'] == 0
    assert set(recorded['topics']) == {'/events', '/rig_state', '/camera_info',
                                       '/projector/camera_info'}
    assert (tmp_path / 'demo_bag' / 'metadata.yaml').exists()
