"""Small rclpy helpers shared by every evspec node (parameters, QoS, main loop).

This is ROS code: it lives outside ``core`` on purpose.
"""

import faulthandler
import signal
import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from rclpy.signals import SignalHandlerOptions

from evspec_driver.core.memory import freeze_startup_objects, retain_freed_memory


def declare_int(node, name, default, lo, hi, description, read_only=False, step=1):
    """Declare an integer parameter with an integer-range descriptor; return its value."""
    descriptor = ParameterDescriptor(
        type=ParameterType.PARAMETER_INTEGER, description=description, read_only=read_only,
        integer_range=[IntegerRange(from_value=int(lo), to_value=int(hi), step=int(step))])
    return node.declare_parameter(name, int(default), descriptor).value


def declare_float(node, name, default, lo, hi, description, read_only=False):
    """Declare a float parameter with a floating-point-range descriptor; return its value."""
    descriptor = ParameterDescriptor(
        type=ParameterType.PARAMETER_DOUBLE, description=description, read_only=read_only,
        floating_point_range=[FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                 step=0.0)])
    return node.declare_parameter(name, float(default), descriptor).value


def declare_str(node, name, default, description, read_only=False):
    """Declare a string parameter; return its value."""
    descriptor = ParameterDescriptor(type=ParameterType.PARAMETER_STRING,
                                     description=description, read_only=read_only)
    return node.declare_parameter(name, str(default), descriptor).value


def declare_bool(node, name, default, description, read_only=False):
    """Declare a boolean parameter; return its value."""
    descriptor = ParameterDescriptor(type=ParameterType.PARAMETER_BOOL,
                                     description=description, read_only=read_only)
    return node.declare_parameter(name, bool(default), descriptor).value


def events_qos(depth=100):
    """Return event-stream QoS: best effort, volatile, keep last ``depth`` (metavision_driver)."""
    return QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE,
                      history=HistoryPolicy.KEEP_LAST, depth=depth)


def latched_qos(depth=1):
    """Return the QoS of state-like topics: reliable, transient local, keep last ``depth``."""
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL,
                      history=HistoryPolicy.KEEP_LAST, depth=depth)


RIG_STATE_DEPTH = 1000
"""History of ``rig_state`` on both ends: a sweep changes the rig ~30 times a second and a
node that falls behind (a loaded machine, bag replay) must still see every change — with
16, a replayed sweep lost its middle bands behind the final SCAN state."""


def rig_state_qos():
    """Return the ``rig_state`` QoS: reliable, transient local, keep last 1000 (~100 kB)."""
    return latched_qos(RIG_STATE_DEPTH)


def reliable_qos(depth=10):
    """Return QoS for low-rate products (cubes, masks): reliable, volatile, keep last N."""
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE,
                      history=HistoryPolicy.KEEP_LAST, depth=depth)


SENSOR_QOS = qos_profile_sensor_data


def diagnostic_array(node, name, level, message, values=None, hardware_id='evspec_rig'):
    """Build a one-status DiagnosticArray stamped with the node clock.

    ``level`` is a DiagnosticStatus level (OK, WARN, ERROR, STALE); ``values`` a dict whose
    items become KeyValue pairs (values formatted with ``str``).
    """
    status = DiagnosticStatus(
        level=level, name=f'{node.get_name()}: {name}', message=message,
        hardware_id=hardware_id,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in (values or {}).items()])
    array = DiagnosticArray(status=[status])
    array.header.stamp = node.get_clock().now().to_msg()
    return array


SPIN_POLL_S = 0.1
"""How often :func:`run_node`'s loop looks at the stop a signal asked for [s]: Ctrl-C ends a
node within it (a signal's Python handler runs only once the executor's wait returns)."""


TEARDOWN_REPORT_S = 10.0
"""A node still tearing down (or exiting) this long after its loop ended prints every
thread's stack [s]."""


class _StopRequest:
    """SIGINT / SIGTERM handler: the first asks the main loop to stop, a second interrupts.

    Nothing is raised at the first signal, so it cannot land inside rclpy's C++ code (a
    KeyboardInterrupt during a message take surfaced as pybind11's "Unable to convert call
    argument" RuntimeError); a second one (a teardown that hangs) raises KeyboardInterrupt.
    """

    def __init__(self):
        self.requested = False

    def __call__(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True


EXECUTORS = ('single', 'events')


def make_executor(kind='single', context=None):
    """Return the executor a node spins on.

    ``single``: rclpy's SingleThreadedExecutor (what :func:`run_node` uses); ``events``:
    rclpy's experimental EventsExecutor (C++ event queue, cheaper per callback: depth_node
    keeps up with 50 instead of 32 scans/s of a 60 Hz bag replay here) — for measurements
    only: depth_node under `ros2 run` on it, stopped by SIGINT, aborted ("Destroying
    callback manager with callbacks remaining") or hung in 4 of 8 runs, so no node runs on
    it.
    """
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind != 'single':
        raise ValueError(f'executor {kind!r}: expected one of {"/".join(EXECUTORS)}')
    return SingleThreadedExecutor(context=context)


def run_node(node_factory, args=None, program=None):
    """Jazzy main loop: init, spin until Ctrl-C / SIGTERM / external shutdown, clean up.

    A configuration error while constructing the node (a ``ValueError`` such as a bad
    parameter, calibration or file, or an ``OSError`` such as a missing file) ends the
    program with exit code 2 and one line on stderr naming the problem, not a traceback.

    Teardown runs in this thread in a fixed order — stop spinning, ``destroy_node``,
    ``rclpy.try_shutdown`` — with the context up until the node is gone. rclpy's own
    signal handler is not installed: it shuts the context down from a thread of its own
    while this one, woken by the same signal, already destroys the node's publishers (the
    node then died in ``Publisher.destroy`` (SIGSEGV) or ``destroy_when_not_in_use``
    (SIGABRT): 2 of 5 fresh-clone CI runs in session 17). Here SIGINT and SIGTERM only
    ask the loop to stop (:class:`_StopRequest`), within ``SPIN_POLL_S``; a signal while
    the node is being built takes effect once it is built.
    """
    # A crash in native code (DDS, OpenCV, numba) prints every thread's Python stack.
    faulthandler.enable()
    # per-scan megabyte buffers reuse freed heap instead of faulting in fresh pages
    retain_freed_memory()
    stop = _StopRequest()
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    executor = SingleThreadedExecutor()
    node = None
    try:
        try:
            node = node_factory()
        except (ValueError, OSError) as error:
            print(f'{program or "node"}: {error}', file=sys.stderr)
            return 2
        # start-up's objects out of the collector's full passes (no 100 ms stall mid-scan)
        freeze_startup_objects()
        executor.add_node(node)
        while not stop.requested and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_POLL_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (RCLError, RuntimeError):
        # after a stop request (a second signal inside rclpy's C++ code surfaces as a
        # RuntimeError) or an rclpy.shutdown elsewhere in the process: a shutdown; with
        # the context up and no signal: a bug, raised
        if rclpy.ok() and not stop.requested:
            raise
    finally:
        # a teardown (or the interpreter's exit after it) that hangs writes every thread's
        # stack to stderr once, so the log says where
        faulthandler.dump_traceback_later(TEARDOWN_REPORT_S, exit=False)
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
