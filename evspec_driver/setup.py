"""ament_python build; executables go to lib/<package> (see setup.cfg)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'evspec_driver'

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
    description='Event codecs, rig model, virtual rig and driver node of the evspec stack.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'driver_node = evspec_driver.driver_node:main',
            'msg_bench = evspec_driver.tools.msg_bench:main',
            'raw_info = evspec_driver.tools.raw_info:main',
            'demo = evspec_driver.tools.demo:main',
            'bag_record = evspec_driver.tools.bag_record:main',
            'bag_play = evspec_driver.tools.bag_play:main',
            'raw_to_bag = evspec_driver.tools.raw_to_bag:main_raw_to_bag',
            'bag_to_raw = evspec_driver.tools.raw_to_bag:main_bag_to_raw',
            'stream_bench = evspec_driver.tools.stream_bench:main',
            'driver_bench = evspec_driver.tools.driver_bench:main',
            'rig_sim = evspec_driver.tools.rig_sim:main',
        ],
    },
)
