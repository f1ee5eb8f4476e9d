"""ament_python build; executables go to lib/<package> (see setup.cfg)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'evspec_spectral'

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
    description='Threshold-sweep multispectral imaging with an event camera.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'spectral_node = evspec_spectral.spectral_node:main',
            'spectral_eval = evspec_spectral.tools.spectral_eval:main',
            'spectral_report = evspec_spectral.tools.spectral_report:main',
        ],
    },
)
