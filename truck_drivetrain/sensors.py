"""What an ECU measures: toothed-wheel speeds, noise, delay (shared/MODEL.md "The HIL plant").

Every publish period T = 1/rate, at t_k = k·T:

- a toothed wheel with N teeth (``wheel_speed_teeth``, ``engine_speed_teeth``)
  counts the edges passed since the last period,
  e_k = ⌊N·q(t_k)/2π⌋ − ⌊N·q(t_{k−1})/2π⌋, and reports the speed
  e_k·2π/(N·T) (quantised to 2π/(N·T) rad/s) and the counted angle
  ⌊N·q/2π⌋·2π/N; N = 0 reports the true speed and angle. The first period
  (k = 0) has no window yet: it reports the true speed;
- white Gaussian noise of std ``sensor_noise_rad_s`` on each speed and
  ``accel_noise`` on the acceleration comes from one generator,
  numpy.random.default_rng(``seed``), three normal draws per period (wheel,
  flywheel, acceleration) whether or not a std is set, so the noise of a
  run never depends on how it is cut into blocks;
- ``sensor_delay`` (a whole number d of periods): the measurement published
  at t_k is the one taken at t_{k−d}, stamped with t_{k−d}; nothing is
  published before the first one arrives.

Units: rad, rad/s, m/s², s; stamps in ns.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import Params, whole_multiple

__all__ = ['Sensors', 'Measurements', 'edge_count_speed']


def edge_count_speed(q_now, q_before, teeth: int, period: float):
    """The toothed-wheel speed over one period (rad/s) from the true angles at its ends.

    ``q_now`` and ``q_before``: the angles (rad; arrays broadcast) at the end
    and the start of the period; ``teeth``: N per revolution; ``period``: T, s.
    (⌊N·q_now/2π⌋ − ⌊N·q_before/2π⌋)·2π/(N·T).
    """
    scale = teeth / (2 * math.pi)
    edges = np.floor(np.asarray(q_now) * scale) - np.floor(np.asarray(q_before) * scale)
    return edges * (2 * math.pi / (teeth * period))


@dataclass
class Measurements:
    """Measurements to publish: stamps (ns, the measurement time) and the values, one row each."""

    stamps_ns: np.ndarray
    wheel_speed: np.ndarray       #: rad/s
    engine_speed: np.ndarray      #: rad/s (flywheel)
    wheel_angle: np.ndarray       #: rad, counted
    engine_angle: np.ndarray      #: rad, counted
    acceleration: np.ndarray      #: m/s²

    def __len__(self):
        return len(self.stamps_ns)


_FIELDS = ('stamps_ns', 'wheel_speed', 'engine_speed', 'wheel_angle', 'engine_angle', 'acceleration')


class Sensors:
    """The sensors of ``params`` sampled at ``rate`` (Hz); feed it the true state tick by tick or in blocks.

    Raises ParameterError when ``sensor_delay`` is not a whole number of periods.
    """

    def __init__(self, params: Params, rate: float):
        self.rate = float(rate)
        self.T = 1.0 / self.rate
        self.teeth_w, self.teeth_f = int(params.wheel_speed_teeth), int(params.engine_speed_teeth)
        self.noise_w = float(params.sensor_noise_rad_s)
        self.noise_a = float(params.accel_noise)
        self.delay = whole_multiple('sensor_delay', params.sensor_delay, self.T,
                                    f'publish periods of {self.T * 1e3:g} ms')
        self.rng = np.random.default_rng(int(params.seed))
        self._prev = None     # (q_wheel, q_fly) of the last period
        self._queue: Measurements | None = None

    def _counted(self, q, teeth):
        if teeth == 0:
            return np.asarray(q, float)
        return np.floor(np.asarray(q) * (teeth / (2 * math.pi))) * (2 * math.pi / teeth)

    def measure(self, stamps_ns, q_wheel, q_fly, w_wheel, w_fly, accel) -> Measurements:
        """Measure a block of consecutive periods (arrays (R,)) and return what is published now."""
        q_wheel, q_fly = np.asarray(q_wheel, float), np.asarray(q_fly, float)
        R = len(q_wheel)
        before_w = np.empty(R)
        before_f = np.empty(R)
        if self._prev is None:
            before_w[0], before_f[0] = np.nan, np.nan
        else:
            before_w[0], before_f[0] = self._prev
        before_w[1:], before_f[1:] = q_wheel[:-1], q_fly[:-1]
        self._prev = (q_wheel[-1], q_fly[-1]) if R else self._prev
        speeds = []
        for q, before, w, teeth in ((q_wheel, before_w, w_wheel, self.teeth_w), (q_fly, before_f, w_fly, self.teeth_f)):
            w = np.array(w, float)
            if teeth:
                first = np.isnan(before)
                counted = edge_count_speed(q, np.where(first, q, before), teeth, self.T)
                w = np.where(first, w, counted)
            speeds.append(w)
        noise = self.rng.standard_normal((R, 3))
        wheel, fly = speeds
        acc = np.array(accel, float)
        if self.noise_w:
            wheel = wheel + self.noise_w * noise[:, 0]
            fly = fly + self.noise_w * noise[:, 1]
        if self.noise_a:
            acc = acc + self.noise_a * noise[:, 2]
        m = Measurements(np.asarray(stamps_ns, np.int64), wheel, fly, self._counted(q_wheel, self.teeth_w),
                         self._counted(q_fly, self.teeth_f), acc)
        if not self.delay:
            return m
        # the delay line: publish the measurements taken d periods ago (the last d wait)
        if self._queue is None:
            joined = m
        else:
            joined = Measurements(*(np.concatenate([getattr(self._queue, f), getattr(m, f)])
                                    for f in _FIELDS))
        keep = max(len(joined) - self.delay, 0)
        self._queue = Measurements(*(getattr(joined, f)[keep:] for f in _FIELDS))
        return Measurements(*(getattr(joined, f)[:keep] for f in _FIELDS))
