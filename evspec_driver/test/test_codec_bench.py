"""Codec benchmark and purity.

benchmark_codecs returns the keys driver_bench relies on; the synthetic stream has the
intended shape; the codec modules stay pure (no rclpy, no message packages).
"""

import ast
from pathlib import Path

import numpy as np

from evspec_driver.core.codec_bench import benchmark_codecs, synthetic_scan_events
from evspec_driver.core.evt3 import Evt3Encoder, decode_evt3

PACKAGE_DIR = Path(__file__).resolve().parents[1] / 'evspec_driver'
CODEC_MODULES = ['core/evt3.py', 'core/evt2.py', 'core/dat.py', 'core/raw_file.py',
                 'core/prophesee_header.py', 'core/codec_errors.py', 'core/codec_numba.py',
                 'core/codec_bench.py', 'tools/raw_info.py']


def test_synthetic_scan_is_dense_and_vectorised():
    events, triggers = synthetic_scan_events(frames=1)
    assert 250_000 < events.size < 350_000
    assert np.all(np.diff(events['t']) >= 0) and triggers.size == 1
    words = np.frombuffer(Evt3Encoder(640, 480).encode(events, triggers), dtype='<u2')
    assert words.size < 0.4 * events.size            # vectors, not one word per event
    assert np.count_nonzero((words >> 12) == 0x4) > words.size / 3
    decoded, decoded_triggers, _ = decode_evt3(words, 640, 480)
    assert np.array_equal(decoded, events) and np.array_equal(decoded_triggers, triggers)


def test_benchmark_returns_the_driver_bench_keys(tmp_path):
    result = benchmark_codecs(frames=1, repeats=1, data_dir=tmp_path)
    for key in ('evt3_decode_mev_s', 'evt3_encode_mev_s'):
        assert result[key] > 0
    assert result['evt3_decode_mev_s_real_sample'] is None   # empty folder: no samples
    assert result['evt2_decode_mev_s_real_sample'] is None
    assert result['backend'] in ('numpy', 'numba')


def test_codec_modules_import_no_ros():
    for relative in CODEC_MODULES:
        tree = ast.parse((PACKAGE_DIR / relative).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or '']
            else:
                continue
            for name in names:
                assert not name.startswith('rclpy') and '_msgs' not in name, (relative, name)
