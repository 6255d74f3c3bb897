"""Configuration sections: one frozen dataclass per section of the scenario file, its fields the YAML's keys.

`Scenario` (nmr_formation/scenario) is a nest of these: the YAML key path is the attribute path
(`noise.seed` is `scn.noise.seed`).  Each field is declared with `setting`, whose metadata says once what the
loader checks and what a node declares:

  what      the description (a node's `--help`, `ros2 param describe`)
  ros       the ROS parameter the field is declared as ('' = the field's own name, None = no node parameter)
  min, max  the node's range for a number; the loader refuses <= 0 when min > 0 and < 0 when min == 0
  check     'positive' or 'nonneg' for a field without a node range (a pair, a loader-only number)
  choices   the allowed values of a string
  dynamic   writable while the node runs (`ros2 param set`)
  degrees   written in degrees in the YAML, held in radians

The sections of the control laws live beside them (`formation.ControllerConfig`, `observer.ObserverConfig`,
`stabilization.StabilizerConfig`, `tracking.TrackerConfig`); `kinematics.Limits` is the limits section; the
run-level ones (plant/simulation, disturbance, noise, watchdog, recording) are here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from .kinematics import DISTURBANCES, make_disturbance

FEEDBACKS = ('state', 'output')         # feedback: odometry of both robots, or poses and an observer estimate
CLOCKS = ('wall', 'lockstep')           # simulation.clock: wall-clock time, or lockstep simulation time on /clock
TIMEOUT = 0.35                          # s: the watchdogs' default (a command or an input older is stale)
RATE = 100.0                            # Hz: the default control rate
RATE_RANGE = (0.1, 10000.0)             # Hz: the rates a node accepts


def setting(default, what: str, *, ros: str | None = '', min=None, max=None, check: str | None = None,
            choices=(), dynamic: bool = False, degrees: bool = False):
    """A section field: its default and what it is (module doc)."""
    return field(default=default, metadata={'what': what, 'ros': ros, 'min': min, 'max': max, 'check': check,
                                            'choices': tuple(choices), 'dynamic': dynamic, 'degrees': degrees})


def rate_setting(what: str = 'control'):
    return setting(RATE, f'{what} rate [Hz]', min=RATE_RANGE[0], max=RATE_RANGE[1])


def section_field(cls, name: str):
    """The dataclass field `name` of the section class `cls`."""
    return next(f for f in fields(cls) if f.name == name)


def ros_name(f) -> str | None:
    """The ROS parameter a section field is declared as, or None."""
    name = f.metadata.get('ros', None)
    return f.name if name == '' else name


def ros_value(value):
    """A section value as a node parameter: floats, a list of floats for a pair, 0.0 for unlimited (inf)."""
    if isinstance(value, bool) or isinstance(value, (int, str)):
        return value
    if isinstance(value, (tuple, list)):
        return [float(v) for v in value]
    x = float(value)
    return 0.0 if math.isinf(x) else x


def ros_parameters(section, *names: str) -> dict:
    """{ROS name: value} of a section's node parameters (those of `names` only, when given), in field order."""
    out = {}
    for f in fields(section):
        ros = ros_name(f)
        if ros is not None and (not names or f.name in names):
            out[ros] = ros_value(getattr(section, f.name))
    return out


# -- the run-level sections ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SimulationConfig:
    """simulation: the plant (integration step, sensors' rate), the modelled latency and the clock."""
    plant_dt: float = setting(0.001, 'plant integration step [s] (RK4)', min=1e-6, max=1.0)
    publish_rate: float = setting(RATE, 'rate of pose and odom [Hz]', min=RATE_RANGE[0], max=RATE_RANGE[1])
    latency: float = setting(0.0, 'pose -> applied command delay modelled by `sim` [s]', ros=None, check='nonneg')
    clock: str = setting('wall', 'wall-clock time, or lockstep simulation time on /clock (`run --clock`)',
                         ros=None, choices=CLOCKS)


@dataclass(frozen=True)
class DisturbanceConfig:
    """disturbance: the slip disturbance, its amplitude and the robots it acts on (`robots` typed to their
    names).  The slip of a disturbed robot is `amplitude` x eta(t) of `type` (kinematics.make_disturbance)."""
    type: str = setting('paper', 'slip disturbance', ros=None, choices=tuple(DISTURBANCES))
    robots: tuple | str = setting('followers', 'followers, all, none or a list of robot names', ros=None)
    amplitude: float = setting(1.0, 'factor on the slip disturbance eta(t) (dimensionless; 1 = as defined, '
                               '0 = undisturbed)', ros='disturbance_amplitude', min=0.0)

    @property
    def eta(self):
        """eta(t) of a disturbed robot (kinematics.make_disturbance), None when it is zero."""
        return make_disturbance(self.type, self.amplitude)


@dataclass(frozen=True)
class NoiseConfig:
    """noise: measurement noise on the published poses (heading_std written in degrees)."""
    position_std: float = setting(0.0, 'std of the noise on the published pose position [m]',
                                  ros='noise_position_std', min=0.0)
    heading_std: float = setting(0.0, 'std of the noise on the published pose heading [rad]',
                                 ros='noise_heading_std', min=0.0, degrees=True)
    seed: int = setting(1, 'seed of the measurement noise', ros='noise_seed', min=0, max=2**31 - 1)


@dataclass(frozen=True)
class WatchdogConfig:
    """watchdog: how old a command or an input may be before a node stops its robot."""
    cmd_timeout: float = setting(TIMEOUT, 'stop (hold v = w = 0) when no cmd_vel arrives within this [s]',
                                 min=1e-3, dynamic=True)
    parent_timeout: float = setting(TIMEOUT, 'an input older than this [s] is stale: publish v = w = 0',
                                    min=1e-3, dynamic=True)


# Topics a recording leaves out unless told otherwise (a regex searched in the name): rosout, the log, as
# `ros2 bag record` users usually do; /parameter_events is recorded, so that live parameter sets are in the bag.
DEFAULT_EXCLUDE = r'^/rosout$'


@dataclass(frozen=True)
class RecordingConfig:
    """recording: whether the run records a bag, and which topics it leaves out (beside /rosout)."""
    enabled: bool = setting(True, 'record every topic to a rosbag2 MCAP', ros=None)
    exclude: str = setting('', 'regex of topics not to record (searched in the name)', ros=None)
