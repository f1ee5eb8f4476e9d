"""The stack launch file parses and names executables the packages really install.

``launch`` / ``launch_ros`` have no PyPI wheels, so the file is checked statically here;
with a ROS install, ``ros2 launch evspec_segmentation evspec_stack.launch.py`` runs it.
"""

import ast
from pathlib import Path

from evspec_driver import testing

LAUNCH = Path(__file__).resolve().parents[1] / 'launch' / 'evspec_stack.launch.py'
ROOT = Path(__file__).resolve().parents[2]


def _node_calls(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'Node':
            keywords = {k.arg: k.value for k in node.keywords}
            yield keywords['package'].value, keywords['executable'].value, keywords


def test_launch_file_parses_and_defines_generate_launch_description():
    tree = ast.parse(LAUNCH.read_text())
    names = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in names


def test_launch_file_names_installed_executables_of_all_four_packages():
    calls = list(_node_calls(ast.parse(LAUNCH.read_text())))
    assert {package for package, _, _ in calls} == {
        'evspec_driver', 'evspec_depth', 'evspec_spectral', 'evspec_segmentation'}
    for package, executable, keywords in calls:
        declared = testing.console_scripts(ROOT / package / 'setup.py')
        assert executable in declared, f'{package} has no executable {executable}'
        assert executable in testing.installed_executables(package)
        assert 'namespace' in keywords  # every node moves with the namespace argument


def test_launch_file_is_installed_where_ros2_launch_finds_it():
    from ament_index_python.packages import get_package_share_directory
    installed = Path(get_package_share_directory('evspec_segmentation')) / 'launch'
    assert (installed / LAUNCH.name).is_file()
