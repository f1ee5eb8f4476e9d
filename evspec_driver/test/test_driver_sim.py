"""driver_node on the live virtual rig: streaming, bias / projector services, diagnostics."""

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter

from evspec_driver.core.evt3 import Evt3Decoder
from evspec_driver.driver_node import DriverNode
from evspec_driver.ros_utils import events_qos, latched_qos
from evspec_msgs.msg import EventPacket, RigState
from evspec_msgs.srv import GetBiases, SetBias, SetProjector


def start(ros, **params):
    params.setdefault('scene', 'plane')
    node = ros.add(DriverNode(context=ros.context, parameter_overrides=[
        Parameter(name, value=value) for name, value in params.items()]))
    client = ros.add(Node('client', context=ros.context))
    received = {'events': [], 'rig_state': [], 'diagnostics': []}
    client.create_subscription(EventPacket, 'events', received['events'].append,
                               events_qos(5000))
    client.create_subscription(RigState, 'rig_state', received['rig_state'].append,
                               latched_qos(16))
    client.create_subscription(DiagnosticArray, '/diagnostics', received['diagnostics'].append,
                               10)
    return node, client, received


def call(ros, client_node, srv_type, name, request):
    client = client_node.create_client(srv_type, name)
    assert ros.spin_until(client.service_is_ready, 10.0)
    return ros.wait_for_future(client.call_async(request), 10.0)


def test_sim_streams_scans_with_a_trigger_per_frame(ros):
    node, _, received = start(ros)
    assert ros.spin_until(lambda: len(received['events']) >= 120, 20.0)
    packets = received['events']
    assert [p.seq for p in packets[:50]] == list(range(packets[0].seq, packets[0].seq + 50))
    decoder = Evt3Decoder(640, 480)
    parts = [decoder.decode(bytes(p.events)) for p in packets]
    events = np.concatenate([e for e, _ in parts])
    triggers = np.concatenate([t for _, t in parts])
    span_us = events['t'][-1] - events['t'][0]
    assert span_us > 50_000 and np.all(np.diff(events['t']) >= 0)
    frames = span_us / 16_667
    assert abs(triggers.size - frames) <= 2, (triggers.size, frames)
    assert events.size / frames > 50_000  # a VGA scan of a plane fills the view


def test_set_bias_takes_effect_from_a_future_sensor_time(ros):
    node, client, received = start(ros)
    assert ros.spin_until(lambda: node.sensor_time_us > 0, 20.0)
    before = node.sensor_time_us
    answer = call(ros, client, SetBias, 'set_bias', SetBias.Request(name='bias_diff_on',
                                                                    value=500))
    assert answer.success and answer.applied_value == 500, answer.message
    assert answer.effective_time_us >= before
    assert ros.spin_until(lambda: any(500 in list(s.bias_values) for s in
                                      received['rig_state']), 5.0)
    latest = received['rig_state'][-1]
    assert latest.effective_time_us == answer.effective_time_us
    assert node.get_parameter('bias_diff_on').value == 500
    biases = call(ros, client, GetBiases, 'get_biases', GetBiases.Request())
    assert dict(zip(biases.names, biases.values))['bias_diff_on'] == 500


def test_bias_refusals_name_the_range_or_rule(ros):
    _, client, _ = start(ros)
    out = call(ros, client, SetBias, 'set_bias', SetBias.Request(name='bias_fo', value=2000))
    assert out.error_code == SetBias.Response.OUT_OF_RANGE and '[1250, 1800]' in out.message
    out = call(ros, client, SetBias, 'set_bias', SetBias.Request(name='bias_diff_on',
                                                                 value=350))
    assert out.error_code == SetBias.Response.OUT_OF_RANGE
    out = call(ros, client, SetBias, 'set_bias', SetBias.Request(name='bias_fo', value=1300))
    assert out.error_code == SetBias.Response.RULE_VIOLATION and 'bias_refr' in out.message
    out = call(ros, client, SetBias, 'set_bias', SetBias.Request(name='bias_diff', value=300))
    assert out.error_code == SetBias.Response.READ_ONLY
    assert out.applied_value == 299


def test_bias_parameters_are_validated_like_the_service(ros):
    node, _, _ = start(ros)
    result = node.set_parameters([Parameter('bias_hpf', value=100)])[0]
    assert not result.successful and 'out of range' in result.reason  # descriptor range
    result = node.set_parameters([Parameter('bias_fo', value=1300)])[0]
    assert not result.successful and 'bias_refr must be <= 1350' in result.reason
    assert node.set_parameters([Parameter('bias_hpf', value=1600)])[0].successful
    assert node.biases['bias_hpf'] == 1600


def test_set_projector_modes_bands_and_refusals(ros):
    node, client, received = start(ros)
    flash = SetProjector.Request(mode=SetProjector.Request.MODE_FLASH, band_name='G',
                                 power=0.5)
    out = call(ros, client, SetProjector, 'set_projector', flash)
    assert out.success, out.message
    assert ros.spin_until(lambda: received['rig_state'] and
                          received['rig_state'][-1].band_name == 'G', 5.0)
    state = received['rig_state'][-1]
    assert (state.projector_mode, state.power) == (RigState.PROJECTOR_FLASH, 0.5)
    assert state.wavelength_nm == 520.0
    by_wavelength = SetProjector.Request(mode=SetProjector.Request.MODE_FLASH,
                                         wavelength_nm=637.0, power=1.0)
    out = call(ros, client, SetProjector, 'set_projector', by_wavelength)
    assert out.success and ' R ' in out.message
    out = call(ros, client, SetProjector, 'set_projector', SetProjector.Request(
        mode=SetProjector.Request.MODE_FLASH, band_name='nir_850', power=1.0))
    assert out.error_code == SetProjector.Response.UNKNOWN_BAND and 'R 638 nm' in out.message
    out = call(ros, client, SetProjector, 'set_projector', SetProjector.Request(
        mode=SetProjector.Request.MODE_FLASH, band_name='R', power=1.5))
    assert out.error_code == SetProjector.Response.OUT_OF_RANGE


def test_lab_rig_refuses_scan_mode(ros):
    _, client, _ = start(ros, calibration='lab', scene='material_panels', projector_mode='flash')
    out = call(ros, client, SetProjector, 'set_projector', SetProjector.Request(
        mode=SetProjector.Request.MODE_SCAN, power=1.0))
    assert out.error_code == SetProjector.Response.UNSUPPORTED_MODE and 'lab' in out.message


def test_diagnostics_report_rates_and_drops(ros):
    _, _, received = start(ros)
    assert ros.spin_until(lambda: any(
        int(dict((v.key, v.value) for v in s.values).get('event_rate_ev_s', 0)) > 0
        for array in received['diagnostics'] for s in array.status), 10.0)
    status = received['diagnostics'][-1].status[0]
    values = {v.key: v.value for v in status.values}
    for key in ('event_rate_ev_s', 'packet_rate_hz', 'dropped_packets', 'backlog_packets',
                'source_status', 'sensor_time_us'):
        assert key in values


def test_sim_source_closed_while_its_thread_starts_stops_cleanly(monkeypatch):
    """A node torn down as its producer starts the rig thread: no join of an unstarted one."""
    import threading

    from evspec_driver.core.calibration import load_calibration
    from evspec_driver.core.sim_source import SimSource
    source = SimSource(load_calibration('portable'), scene='plane', distance_m=0.6)
    real_start = threading.Thread.start

    def start_after_close(thread):
        source.close()          # the teardown lands between the thread's creation and start
        real_start(thread)

    monkeypatch.setattr(threading.Thread, 'start', start_after_close)
    assert list(source.items()) == []       # stopped: nothing streamed
    monkeypatch.undo()
    source.close()
    assert source._thread is not None and not source._thread.is_alive()
