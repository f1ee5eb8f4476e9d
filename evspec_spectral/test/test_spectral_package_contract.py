"""Package contracts of evspec_spectral: lint, pure cores, and the `ros2 run` contract."""

from pathlib import Path

from evspec_driver.testing import package_contract_tests

PACKAGE_DIR = Path(__file__).resolve().parents[1]
globals().update(package_contract_tests('evspec_spectral', PACKAGE_DIR))
