"""Colour-chart evaluation: patch masks, patch means and mean CIE 1976 ΔE of a cube.

For the demo: :func:`chart_delta_e_from_cube` takes a cube (bands × H × W relative
reflectance, as ``spectral/cube`` carries it) and returns the mean ΔE against the
ColorChecker ground truth, rendering the virtual ``color_chart`` scene itself to know which
pixel belongs to which patch. Conventions (patches, D65, CIE 1931 2°, linear sRGB) are
those of :mod:`.colour_correction`. Pure numpy (+ evspec_driver's scenes).
"""

import numpy as np

from . import colour_correction as cc

RGB_NOMINAL_NM = {'R': 640.0, 'G': 520.0, 'B': 450.0}
RGB_WINDOWS_NM = {'R': (590.0, 700.0), 'G': (495.0, 580.0), 'B': (400.0, 495.0)}


class ChartError(ValueError):
    """A cube or render that cannot be evaluated against the chart."""


def rgb_band_indices(wavelengths_nm):
    """Pick the (r, g, b) band indices nearest 640 / 520 / 450 nm in the visible windows.

    Returns None when one of the three is missing (no colour image from these bands).
    """
    wavelengths = [float(w) for w in wavelengths_nm]
    picks = []
    for key in 'RGB':
        lo, hi = RGB_WINDOWS_NM[key]
        inside = [i for i, w in enumerate(wavelengths) if lo <= w < hi]
        if not inside:
            return None
        picks.append(min(inside, key=lambda i: abs(wavelengths[i] - RGB_NOMINAL_NM[key])))
    return tuple(picks)


def patch_masks(render, erode_px=3):
    """Boolean (H, W) masks of the 24 patches (material ids), eroded by ``erode_px`` pixels.

    Erosion keeps the pixels whose neighbourhood is the same patch (edges mix patches and
    the board). Raises :class:`ChartError` if a patch is not visible.
    """
    from scipy import ndimage

    from evspec_driver.core import spectra
    masks = []
    for index in range(1, 25):
        mask = render.material_id == spectra.material_id(f'checker_{index:02d}')
        if erode_px:
            mask = ndimage.binary_erosion(mask, iterations=int(erode_px))
        if not mask.any():
            raise ChartError(f'patch {index} is not visible in the render')
        masks.append(mask)
    return masks


def patch_means(planes, masks):
    """Mean of each plane over each mask, ignoring NaN: (P, B) float64 (NaN = none)."""
    planes = np.asarray(planes, dtype=np.float64)
    if planes.ndim == 2:
        planes = planes[None]
    out = np.full((len(masks), planes.shape[0]), np.nan)
    for p, mask in enumerate(masks):
        values = planes[:, mask]
        finite = np.isfinite(values)
        counts = finite.sum(1)
        sums = np.where(finite, values, 0.0).sum(1)
        out[p] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return out


def chart_delta_e(patch_rgb, calibration=None, rgb_names=('R', 'G', 'B'),
                  rgb_bands=None):
    """Mean CIE 1976 ΔE of 24 patch colours, raw / white-balanced / curve-corrected.

    ``patch_rgb``: (24, 3) relative reflectance in the R, G, B bands. ``calibration``: a
    :class:`.colour_correction.ColourCalibration` whose channels ``rgb_names`` are applied;
    None fits white balance and curve on this chart's greys (what the paper reports).
    ``rgb_bands``: ((λ, FWHM) × 3) needed for that fit (default the portable lasers).
    Returns ``{'raw', 'wb', 'curve'}`` means and ``per_patch`` lists; a patch without an
    estimate (NaN) is scored as black (0 reflectance), so a missing patch costs.
    """
    rgb = np.nan_to_num(np.asarray(patch_rgb, dtype=np.float64), nan=0.0)
    if rgb.shape != (24, 3):
        raise ChartError(f'patch_rgb must be (24, 3), got {rgb.shape}')
    if calibration is None:
        if rgb_bands is None:
            rgb_bands = ((638.0, 2.0), (520.0, 2.0), (450.0, 2.0))
        greys = [g - 1 for g in cc.GREY_PATCHES]
        calibration = cc.fit_colour_calibration(
            {name: rgb[greys, k] for k, name in enumerate(rgb_names)},
            {name: rgb_bands[k] for k, name in enumerate(rgb_names)})
    lab_ref, _ = cc.chart_reference()
    out = {'per_patch': {}}
    for stage in cc.STAGES:
        corrected = np.stack([calibration.apply(name, rgb[:, k], stage)
                              for k, name in enumerate(rgb_names)], axis=1)
        errors = cc.delta_e_1976(cc.lab_from_linear_srgb(np.maximum(corrected, 0.0)),
                                 lab_ref)
        out[stage] = float(np.mean(errors))
        out['per_patch'][stage] = [round(float(e), 2) for e in errors]
    return out


def ideal_patch_rgb(rgb_bands=((638.0, 2.0), (520.0, 2.0), (450.0, 2.0))):
    """Exact band reflectance (24, 3) of the patches in three bands (the ideal bound)."""
    from evspec_driver.core import spectra
    return np.array([[spectra.band_reflectance(f'checker_{i:02d}', w, b) for w, b in rgb_bands]
                     for i in range(1, 25)])


def chart_delta_e_from_cube(reflectance, wavelengths_nm, calibration='portable',
                            distance_m=0.6, colour_calibration=None, erode_px=3,
                            bandwidths_nm=None, band_names=None, **scene_params):
    """Mean ΔE of a cube of the virtual colour chart (the demo's one-call check).

    ``reflectance``: (B, H, W) relative reflectance (NaN = none), e.g. from
    ``spectral/cube``; ``wavelengths_nm``: (B,) band centres (R, G, B picked by
    :func:`rgb_band_indices`); ``calibration``: the rig (name or Calibration) and
    ``distance_m`` / ``scene_params``: the chart scene the driver renders. A cube that was
    already colour corrected should be scored at stage ``raw``; ``band_names`` name the
    cube's bands for ``colour_calibration`` (default R, G, B). Returns the dict of
    :func:`chart_delta_e`.

    Example (a demo script holding a received ``spectral/cube`` message ``msg``)::

        from evspec_spectral.conversions import cube_from_msg
        cube = cube_from_msg(msg)
        scores = chart_delta_e_from_cube(cube.reflectance, cube.wavelengths_nm,
                                         bandwidths_nm=cube.bandwidths_nm)
        print(scores['raw'])   # ΔE of the cube as published (curve-corrected by the node)
    """
    from evspec_driver.core import calibration as cal
    from evspec_driver.core import scenes
    cube = np.asarray(reflectance, dtype=np.float64)
    picks = rgb_band_indices(wavelengths_nm)
    if picks is None:
        raise ChartError(f'the cube has no R, G and B bands (wavelengths {list(wavelengths_nm)})')
    rig = cal.load_calibration(calibration)
    if cube.ndim != 3 or cube.shape[1:] != (rig.camera.height, rig.camera.width):
        raise ChartError(f'cube shape {cube.shape} does not match the {rig.camera.width}x'
                         f'{rig.camera.height} camera')
    render = scenes.make_scene('color_chart', distance_m=distance_m, **scene_params).render(rig)
    masks = patch_masks(render, erode_px)
    means = patch_means(cube[list(picks)], masks)
    bands = [(float(wavelengths_nm[i]),
              float(bandwidths_nm[i]) if bandwidths_nm is not None else 2.0) for i in picks]
    names = tuple(band_names[i] for i in picks) if band_names is not None else ('R', 'G', 'B')
    return chart_delta_e(means, colour_calibration, rgb_names=names, rgb_bands=bands)
