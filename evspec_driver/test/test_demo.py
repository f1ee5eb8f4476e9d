"""The main job so far: `make demo` runs real nodes on real DDS and records a lossless bag."""

import json
import signal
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


# a stand-in node: notes its SIGINT in a shared file, then exits 0 (mode 0), ignores it
# (1: "stubborn") or aborts itself (2: a crash at teardown)
_CHILD = '''
import os, signal, sys, time
name, notes, mode = sys.argv[1], sys.argv[2], sys.argv[3]
def on_sigint(*_):
    with open(notes, 'a') as f:
        f.write(name + '\\n')
    if mode == '2':
        os.abort()
    if mode == '0':
        sys.exit(0)
signal.signal(signal.SIGINT, on_sigint)
print('ready', flush=True)
time.sleep(60)
'''


def test_stop_takes_the_processes_down_one_by_one_last_started_first(tmp_path):
    from evspec_driver.tools.demo import _stop
    notes = tmp_path / 'sigints.txt'
    processes = {}
    for name, mode in (('recorder', '0'), ('stubborn', '1'), ('crashing', '2'),
                       ('consumer', '0'), ('source', '0')):
        processes[name] = subprocess.Popen(
            [sys.executable, '-c', _CHILD, name, str(notes), mode],
            stdout=subprocess.PIPE, text=True, cwd=tmp_path)    # (a core file lands there)
        assert processes[name].stdout.readline().strip() == 'ready'   # handler installed
    codes, exit_s = _stop(processes, timeout_s=1.0)
    for process in processes.values():
        process.stdout.close()
    assert notes.read_text().split() == ['source', 'consumer', 'crashing', 'stubborn',
                                         'recorder']
    assert codes['source'] == codes['consumer'] == codes['recorder'] == 0
    # the one that ignored SIGINT: its code says that it was the demo that aborted it;
    # the one that aborted by itself keeps its bare signal code
    assert codes['stubborn'] == '-6 (still running 1 s after SIGINT: SIGABRT sent)'
    assert codes['crashing'] == -signal.SIGABRT
    assert set(exit_s) == set(processes) and exit_s['stubborn'] >= 1.0


def test_log_tail_reads_the_end_of_a_log_or_says_why_there_is_none(tmp_path):
    from evspec_driver.tools.demo import _log_tail
    log = tmp_path / 'driver_node.log'
    log.write_bytes(b'ready\n' + b'x' * 1000 + b'\nFatal Python error: Aborted\n')
    assert _log_tail(log, chars=40).endswith('Fatal Python error: Aborted')
    assert len(_log_tail(log, chars=40)) <= 40
    assert _log_tail(tmp_path / 'missing.log').startswith('(no log: ')
