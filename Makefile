# evspec: `make test` on a fresh clone sets everything up, builds and runs every test.
SHELL := /bin/bash
.DEFAULT_GOAL := help
ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST))))
ENV := source $(ROOT)/env.sh
PYTEST_ARGS ?=

.PHONY: help setup build test test-fast lint demo bags check-dds clean distclean

help:
	@echo "make setup      venv (ROS 2 Jazzy wheels + numpy/OpenCV/Open3D/rosbags/mcap/pytest) + colcon build"
	@echo "make test       setup if needed, build, run every test (what CI runs)"
	@echo "make demo       the whole job: bags/ Masoala sample through all four nodes -> out/ (LIVE=1: live virtual rig)"
	@echo "make bags       regenerate the sample recordings in bags/ with the virtual rig"
	@echo "make check-dds  capture non-loopback traffic while nodes talk; fail on any DDS packet"
	@echo "make lint       flake8 (ament config) + pep257 over the Python packages"

setup:
	@scripts/setup.sh

build: setup

test: setup
	@$(ENV) && scripts/run_tests.sh $(PYTEST_ARGS)

lint: setup
	@$(ENV) && scripts/run_tests.sh -k "flake8 or pep257"

# Regenerate the sample recordings in bags/ (deterministic; the committed ones are the result).
bags: setup
	@$(ENV) && python -P bags/generate_bags.py

# LIVE=1: the canopy phase on the live virtual rig instead of the bags/ sample recording.
demo: setup
	@$(ENV) && python -P -m evspec_segmentation.tools.demo $(if $(filter 1 yes true,$(LIVE)),--live) $(DEMO_ARGS)

check-dds: setup
	@$(ENV) && python -m pytest -q -p no:cacheprovider evspec_driver/test/test_dds_loopback.py -rs

clean:
	rm -rf build install log .setup-timing

distclean: clean
	rm -rf .venv out
