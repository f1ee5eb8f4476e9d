"""spectral_report on a bag, chart ΔE of a cube (the demo's one-call check), eval pieces."""

import json

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from evspec_driver.core import calibration as cal
from evspec_driver.core import scenes
from evspec_driver.core.bags import BagWriter
from evspec_spectral.conversions import cube_from_msg, cube_msg, rgb_from_image, rgb_image_msg
from evspec_spectral.core import chart
from evspec_spectral.core.cube import SpectralCube, srgb8


@pytest.fixture(scope='module')
def ideal_chart_cube():
    """Return the chart's exact band reflectance as a cube (what a perfect sweep gives)."""
    calib = cal.load_calibration('portable')
    render = scenes.make_scene('color_chart', distance_m=0.6).render(calib)
    reflectance = np.moveaxis(np.array(render.reflectance, np.float32), -1, 0)
    return SpectralCube(reflectance=reflectance, band_names=('R', 'G', 'B'),
                        wavelengths_nm=(638.0, 520.0, 450.0), bandwidths_nm=(2.0, 2.0, 2.0),
                        method=0, sweep_bias='bias_pr', capture_duration_s=3.0,
                        reference='panel_99')


def test_chart_delta_e_of_a_perfect_cube_is_the_ideal_bound(ideal_chart_cube):
    cube = ideal_chart_cube
    scores = chart.chart_delta_e_from_cube(cube.reflectance, cube.wavelengths_nm,
                                           bandwidths_nm=cube.bandwidths_nm)
    assert scores['raw'] == pytest.approx(7.99, abs=0.1)
    with pytest.raises(chart.ChartError, match='no R, G and B'):
        chart.chart_delta_e_from_cube(cube.reflectance, (650.0, 700.0, 850.0))


def test_messages_round_trip(ideal_chart_cube):
    msg = cube_msg(ideal_chart_cube, _stamp(), 'cam')
    back = cube_from_msg(msg)
    assert np.array_equal(back.reflectance, ideal_chart_cube.reflectance, equal_nan=True)
    rgb = srgb8(ideal_chart_cube, (0, 1, 2))
    image = rgb_image_msg(rgb, _stamp(), 'cam')
    assert image.step == 3 * 640 and np.array_equal(rgb_from_image(image), rgb)
    assert srgb8(ideal_chart_cube, (0, 1, 2))[0, 0].tolist() != [0, 0, 0]


def _stamp():
    from builtin_interfaces.msg import Time
    return Time(sec=1, nanosec=2)


def test_spectral_report_writes_rgb_png_and_the_chart_delta_e(tmp_path, ideal_chart_cube,
                                                              capsys):
    from evspec_spectral.tools import spectral_report
    bag = tmp_path / 'sweep_bag'
    cube = cube_msg(ideal_chart_cube, _stamp(), 'cam')
    image = rgb_image_msg(srgb8(ideal_chart_cube, (0, 1, 2)), _stamp(), 'cam')
    with BagWriter(bag) as writer:
        writer.add_topic('/spectral/cube', 'evspec_msgs/msg/MultispectralCube')
        writer.add_topic('/spectral/rgb', 'sensor_msgs/msg/Image')
        writer.write('/spectral/cube', 10, serialize_message(cube))
        writer.write('/spectral/rgb', 11, serialize_message(image))
    rc = spectral_report.main(['--rgb-bag', str(bag), '--out', str(tmp_path / 'out'),
                               '--chart'])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and (tmp_path / 'out' / 'rgb.png').is_file()
    assert summary['chart_delta_e']['as_published'] == pytest.approx(7.99, abs=0.1)
    from PIL import Image
    assert Image.open(tmp_path / 'out' / 'rgb.png').size == (640, 480)
    assert spectral_report.main(['--rgb-bag', str(tmp_path / 'missing'), '--out',
                                 str(tmp_path / 'o2')]) == 2
