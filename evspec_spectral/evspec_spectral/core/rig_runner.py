"""Run a sweep directly on a :class:`~evspec_driver.core.virtual_rig.VirtualRig` (no ROS).

Executes a :class:`~.program.SweepProgram` the way spectral_node does through the driver's
services, but synchronously: every change takes effect at the next frame start (the rig's
``time_us``, what the driver returns as ``effective_time_us``), frames are fed to the same
:class:`~.assembly.SweepAssembler`. A real driver needs a frame or two to apply a change;
here none is wasted, so ``capture_duration_s`` is the sensor time the flashes themselves
take (plus one flash per step per started ``settle_time_us``). Used by ``spectral_eval``
and the tests. Pure numpy.
"""

from dataclasses import dataclass

from evspec_driver.core import projector as pj

from .assembly import SweepAssembler
from .cube import build_cube
from .program import Collect, SetBias, SetProjector, SweepProgram, restore_actions
from .sweep import METHOD_COUNTING, SweepError


@dataclass
class RigSweep:
    """What :func:`run_sweep` returns: the cube, the assembler and the program."""

    cube: object
    assembler: SweepAssembler
    program: SweepProgram
    frames: int


def flash_period_us(calibration, band):
    """Flash period [µs] of the rig in FLASH mode (laser frame or chopper period)."""
    return pj.frame_period_us(calibration, pj.ProjectorState('FLASH', band=band))


def run_sweep(rig, goal, reference=None, colour_calibration=None, stage='curve',
              settings=None, settle_time_us=0, power=1.0, codes_per_decade=None,
              image=None, max_extra_frames=10, restore=True):
    """Sweep ``goal`` on ``rig``; return a :class:`RigSweep`.

    ``image``: optional projector image (lines, samples[, B]) shown during the flashes
    (projected-image test). Raises :class:`~.sweep.SweepError` (NO_EVENTS) when a step
    gets its flashes within ``max_extra_frames`` frames more than it needs.
    """
    calib = rig.calibration
    assembler = SweepAssembler(rig.width, rig.height, flash_period_us(calib, goal.bands[0]),
                               settle_time_us, count_events=goal.method == METHOD_COUNTING)
    initial_biases = rig.biases
    initial_projector = rig.projector
    program = SweepProgram(goal, assembler, initial_biases, reference, settings, power,
                           codes_per_decade)
    frames = 0
    for action in program.actions():
        if isinstance(action, Collect):
            waited = 0
            while assembler.flashes(action.key) < action.flashes:
                if waited >= action.flashes + max_extra_frames:
                    raise SweepError(SweepError.NO_EVENTS,
                                     f'step {action.step} of band {goal.bands[action.band_index]}'
                                     f': no usable flash in {waited} frames')
                frame = rig.frame()
                assembler.add(frame.events, frame.triggers)
                assembler.flush(frame.t_end_us)
                frames += 1
                waited += 1
            continue
        _apply(rig, action, image)
        assembler.set_segment(rig.time_us, action.key, goal.flashes_per_step)
    assembler.set_segment(rig.time_us, None)
    if restore:
        mode = initial_projector
        for action in restore_actions(initial_biases, rig.biases,
                                      (mode.mode, mode.band, mode.power)):
            if isinstance(action, SetProjector):
                rig.set_projector(initial_projector, effective_time_us=rig.time_us)
            else:
                _apply(rig, action, None)
    band_info = {b.name: (b.wavelength_nm, b.bandwidth_nm) for b in calib.bands}
    cube = build_cube(assembler, goal, band_info, reference, colour_calibration, stage,
                      codes_per_decade)
    return RigSweep(cube=cube, assembler=assembler, program=program, frames=frames)


def _apply(rig, action, image):
    if isinstance(action, SetBias):
        rig.set_biases({action.name: int(action.value)}, effective_time_us=rig.time_us)
    elif isinstance(action, SetProjector):
        rig.set_projector(pj.ProjectorState(action.mode, band=action.band,
                                            power=float(action.power), image=image),
                          effective_time_us=rig.time_us)
