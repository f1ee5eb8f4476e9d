"""Launch the whole evspec stack: driver -> depth -> spectral -> segmentation.

Virtual rig: ``ros2 launch evspec_segmentation evspec_stack.launch.py``.
Bag replay of a recorded sweep: add ``backend:=bag input_path:=<bag> spectral_mode:=replay``.
A real camera: ``with_driver:=false`` and run metavision_driver (node name ``event_camera``)
in the same namespace; depth and spectral subscribe to its event_camera_msgs/EventPacket on
``event_camera/events``.

All topics are relative, so ``namespace:=/drone1/evspec`` moves the whole rig.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

ARGUMENTS = {
    'namespace': ('', 'namespace of every evspec node and topic'),
    'with_driver': ('true', 'start evspec_driver/driver_node (false: use a real camera)'),
    'backend': ('sim', 'driver backend: sim, raw or bag'),
    'input_path': ('', 'raw: RAW/DAT file; bag: bag folder'),
    'calibration': ('portable', 'rig calibration: portable, lab or a YAML path'),
    'scene': ('canopy', 'sim: virtual-rig scene'),
    'spectral_mode': ('live', 'spectral_node: live (sweep action) or replay (recorded sweeps)'),
    'reflectance_max': ('1.0', 'depth: brightest surface expected at the scan laser, x the '
                               '99 % panel (0.15 for a canopy under the 638 nm laser)'),
    'bias_diff_off': ('221', 'driver: OFF threshold bias (Gen3.1 default 221; 150 for a '
                             'canopy, whose OFF events otherwise saturate the readout)'),
    'sync_tolerance_s': ('0.5', 'segmentation: max stamp difference of a colour/depth pair'),
    'use_sim_time': ('false', 'follow /clock'),
}


def generate_launch_description():
    """Declare the arguments and the four nodes."""
    config = {name: LaunchConfiguration(name) for name in ARGUMENTS}
    common = {'use_sim_time': config['use_sim_time']}
    namespace = config['namespace']
    return LaunchDescription([
        *[DeclareLaunchArgument(name, default_value=default, description=text)
          for name, (default, text) in ARGUMENTS.items()],
        Node(package='evspec_driver', executable='driver_node', namespace=namespace,
             condition=IfCondition(config['with_driver']), output='screen',
             parameters=[common, {'backend': config['backend'],
                                  'input_path': config['input_path'],
                                  'calibration': config['calibration'],
                                  'scene': config['scene'],
                                  'bias_diff_off': config['bias_diff_off']}]),
        Node(package='evspec_depth', executable='depth_node', namespace=namespace,
             output='screen', parameters=[common, {'calibration': config['calibration'],
                                                   'reflectance_max':
                                                       config['reflectance_max']}]),
        Node(package='evspec_spectral', executable='spectral_node', namespace=namespace,
             output='screen', parameters=[common, {'calibration': config['calibration'],
                                                   'mode': config['spectral_mode']}]),
        Node(package='evspec_segmentation', executable='segmentation_node',
             namespace=namespace, output='screen',
             parameters=[common, {'sync_tolerance_s': config['sync_tolerance_s']}]),
    ])
