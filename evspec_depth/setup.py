"""ament_python build; executables go to lib/<package> (see setup.cfg)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'evspec_depth'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='evspec maintainers',
    maintainer_email='maintainers@evspec.dev',
    description='Depth from event-based structured light.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'depth_node = evspec_depth.depth_node:main',
            'depth_offline = evspec_depth.tools.depth_offline:main',
            'depth_eval = evspec_depth.tools.depth_eval:main',
            'depth_bench = evspec_depth.tools.depth_bench:main',
            'depth_report = evspec_depth.tools.depth_report:main',
            'depth_calibrate = evspec_depth.tools.depth_calibrate:main',
        ],
    },
)
