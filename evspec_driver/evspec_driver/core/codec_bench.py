"""Codec speed measurement: a synthetic laser-scan EVT 3.0 stream and ``benchmark_codecs``.

The synthetic stream imitates what the structured-light rig sends to the driver: a VGA
(640x480) sensor, one projector scan per 16 667 us frame of which ~13 000 us are active; at
each microsecond of the active scan the laser line lights short runs of consecutive pixels
in one or two rows, all with the same timestamp; ~300 k events per scan; a rising trigger at
each frame start. It is encoded with :class:`~evspec_driver.core.evt3.Evt3Encoder`, so it is
dense in VECT_BASE_X + VECT_12/VECT_12/VECT_8 words like a real Gen3/Gen4 stream under load.
"""

import os
import statistics
import time
from pathlib import Path

import numpy as np

from .events import EVENT_DTYPE, TRIGGER_DTYPE

FRAME_PERIOD_US = 16_667
ACTIVE_SCAN_US = 13_000


def synthetic_scan_events(frames=4, width=640, height=480, events_per_frame=300_000, seed=0):
    """Laser-scan-like CD events and frame-start triggers.

    Returns ``(events, triggers)``: ``EVENT_DTYPE`` (n,) sorted by t [us] with n close to
    ``frames * events_per_frame``, and ``TRIGGER_DTYPE`` (frames,) (id 0, rising edge).
    """
    rng = np.random.default_rng(seed)
    ticks = ACTIVE_SCAN_US
    runs_per_tick = 1
    mean_run = events_per_frame / (ticks * runs_per_tick)
    parts = []
    for frame in range(frames):
        frame_start = frame * FRAME_PERIOD_US
        tick = np.repeat(np.arange(ticks), runs_per_tick)
        run_length = np.clip(rng.normal(mean_run, mean_run / 4, tick.size).round(), 1,
                             width // 2).astype(np.int64)
        row = (tick * height // ticks + rng.integers(0, 2, tick.size)) % height
        start = rng.integers(0, width - run_length + 1)
        run_first = np.cumsum(run_length) - run_length
        offset = np.arange(int(run_length.sum())) - np.repeat(run_first, run_length)
        events = np.empty(offset.size, dtype=EVENT_DTYPE)
        events['t'] = frame_start + np.repeat(tick, run_length)
        events['x'] = np.repeat(start, run_length) + offset
        events['y'] = np.repeat(row, run_length)
        events['p'] = np.repeat(rng.integers(0, 2, tick.size), run_length)
        parts.append(events)
    events = np.concatenate(parts)
    triggers = np.zeros(frames, dtype=TRIGGER_DTYPE)
    triggers['t'] = np.arange(frames) * FRAME_PERIOD_US
    triggers['p'] = 1
    return events, triggers


def _median_seconds(function, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def default_prophesee_data_dir():
    """Folder of the real Prophesee samples (may not exist).

    ``$EVSPEC_PROPHESEE_DATA``, else ``../shared/data/prophesee`` beside the repository
    (``$EVSPEC_ROOT`` from env.sh, the source checkout this file is in, or the working
    directory), whichever exists first.
    """
    from_env = os.environ.get('EVSPEC_PROPHESEE_DATA')
    if from_env:
        return Path(from_env)
    roots = [Path(os.environ['EVSPEC_ROOT'])] if os.environ.get('EVSPEC_ROOT') else []
    roots += [Path(__file__).resolve().parents[3], Path.cwd()]
    candidates = [root.resolve().parent / 'shared' / 'data' / 'prophesee' for root in roots]
    return next((c for c in candidates if c.is_dir()), candidates[0])


def benchmark_codecs(frames=6, repeats=5, data_dir=None, backend=None):
    """Measure codec speeds on one core; medians over ``repeats`` runs.

    frames:   synthetic VGA laser-scan frames (~300 k events each) to encode / decode.
    data_dir: folder with ``evt3_sample.raw`` / ``evt2_sample.raw`` (default
              :func:`default_prophesee_data_dir`); real-sample keys are ``None`` if absent.
    backend:  'numpy', 'numba' or None (the codecs' default) for the encoder and decoders.
    Returns a dict with ``evt3_decode_mev_s``, ``evt3_encode_mev_s`` (synthetic stream),
    ``evt3_decode_mev_s_real_sample``, ``evt2_decode_mev_s_real_sample`` [million events/s]
    plus the event counts and the backend used.
    """
    from .evt2 import Evt2Decoder
    from .evt3 import Evt3Decoder, Evt3Encoder
    from .raw_file import read_raw_header

    events, triggers = synthetic_scan_events(frames=frames)
    encoded = Evt3Encoder(width=640, height=480, backend=backend).encode(events, triggers)

    def encode():
        Evt3Encoder(width=640, height=480, backend=backend).encode(events, triggers)

    def decode():
        Evt3Decoder(width=640, height=480, backend=backend).decode(encoded)

    decode()   # warm-up (numba compilation, page faults)
    result = {
        'evt3_decode_mev_s': events.size / _median_seconds(decode, repeats) / 1e6,
        'evt3_encode_mev_s': events.size / _median_seconds(encode, repeats) / 1e6,
        'evt3_decode_mev_s_real_sample': None,
        'evt2_decode_mev_s_real_sample': None,
        'synthetic_events': int(events.size),
        'synthetic_bytes': len(encoded),
        'backend': Evt3Decoder(backend=backend).backend,
    }
    folder = Path(data_dir) if data_dir is not None else default_prophesee_data_dir()
    for name, key, decoder_class in (('evt3_sample.raw', 'evt3_decode_mev_s_real_sample',
                                      Evt3Decoder),
                                     ('evt2_sample.raw', 'evt2_decode_mev_s_real_sample',
                                      Evt2Decoder)):
        path = folder / name
        if not path.is_file():
            continue
        header = read_raw_header(path)
        payload = path.read_bytes()[header.data_offset:]

        def decode_real(decoder_class=decoder_class, header=header, payload=payload):
            return decoder_class(width=header.width, height=header.height,
                                 backend=backend).decode(payload)

        count = decode_real()[0].size
        result[key] = count / _median_seconds(decode_real, repeats) / 1e6
    return result
