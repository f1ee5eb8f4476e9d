"""Pure-numpy cores of evspec_spectral (no rclpy, no message packages).

:func:`rgb_from_rig` is the rig-level entry point other packages use (the segmentation
trainer, the demo): one R, G, B threshold sweep on a virtual rig → what ``spectral_node``
publishes on ``spectral/rgb``.
"""

RGB_SWEEP = {'sweep_bias': 'bias_pr', 'start': 1800, 'stop': 975, 'steps': 30, 'flashes': 2}
"""The default RGB sweep (bias_pr 1800 → 975 codes, 30 steps, 2 flashes per step): the
paper's chart sweep bias, the range of ``evaluation.SWEEP_RANGES``, ≈ 1 s per band."""


def rgb_from_rig(rig, sweep=None, reference=None, colour_calibration=None, stage='curve',
                 exposure=1.0):
    """Run one R, G, B threshold sweep on ``rig``; return the (H, W, 3) uint8 sRGB image.

    ``rig``: a :class:`~evspec_driver.core.virtual_rig.VirtualRig` with R, G, B bands
    (portable calibration); ``sweep``: overrides of :data:`RGB_SWEEP`; ``reference`` /
    ``colour_calibration`` / ``stage`` / ``exposure``: as ``spectral_node``'s
    ``reference_file`` / ``colour_calibration`` / ``cube_stage`` / ``rgb_exposure`` (the
    node's defaults: no reference panel map, no colour calibration, each band scaled by its
    own maximum). The rig's biases and projector are restored afterwards. Raises
    :class:`~.sweep.SweepError` when the rig has no R, G and B bands or a step gets no
    flash.
    """
    from .chart import rgb_band_indices
    from .cube import srgb8
    from .evaluation import make_goal
    from .rig_runner import run_sweep
    from .sweep import METHOD_THRESHOLD, SweepError

    params = dict(RGB_SWEEP, **(sweep or {}))
    calib = rig.calibration
    wavelengths = {b.name: b.wavelength_nm for b in calib.bands}
    names = list(wavelengths)
    picks = rgb_band_indices([wavelengths[n] for n in names])
    if picks is None:
        raise SweepError(SweepError.INVALID_GOAL,
                         f'rig {calib.name!r} has no red, green and blue bands ({names})')
    bands = tuple(names[i] for i in picks)
    goal = make_goal(calib, params['sweep_bias'], params['steps'], params['flashes'],
                     METHOD_THRESHOLD, rig.biases, bands, params['start'], params['stop'])
    result = run_sweep(rig, goal, reference=reference, colour_calibration=colour_calibration,
                       stage=stage)
    cube_picks = rgb_band_indices(result.cube.wavelengths_nm)
    return srgb8(result.cube, cube_picks, exposure)
