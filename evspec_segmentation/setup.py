"""ament_python build; executables go to lib/<package> (see setup.cfg)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'evspec_segmentation'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    # the shipped classifier weights live inside the Python package, found next to the code
    package_data={PACKAGE: ['models/*.npz']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=False,  # the models are read from files beside the code
    maintainer='evspec maintainers',
    maintainer_email='maintainers@evspec.dev',
    description='RGB-D leaf / branch / background segmentation.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'segmentation_node = evspec_segmentation.segmentation_node:main',
            'seg_train = evspec_segmentation.tools.seg_train:main',
            'seg_eval = evspec_segmentation.tools.seg_eval:main',
            'demo = evspec_segmentation.tools.demo:main',
        ],
    },
)
