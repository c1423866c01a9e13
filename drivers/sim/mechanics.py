"""Motion of a simulated axis (linear stage in mm, rotary holder in degrees) in time.

Moves follow trapezoidal velocity profiles with finite acceleration; a constant-speed move can
carry a slow speed ripple (``ripple``: relative amplitude), the non-uniform motion that 000_...
assumed away and that fusion must survive by using recorded positions. Everything is a pure
function of the time you ask about, so the axis works on real and virtual time alike.

Two imperfections of a real leadscrew stage (0 turns each off):

* **backlash** (``backlash``): after a reversal the motor turns through the play before the
  carriage follows, so the carriage (:meth:`AxisMechanics.carriage`, what the scene moves with)
  trails the motor position by half the play in the direction of the last motion;
* **encoder quantisation** (``encoder``): the controller reports the motor position in whole
  counts (:meth:`AxisMechanics.reported`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class Segment:
    t0: float
    x0: float
    v0: float
    a: float
    duration: float  # math.inf for an open-ended segment
    ripple: float = 0.0  # relative sinusoidal speed ripple (cruise segments only)
    ripple_period: float = 1.0

    def position(self, t: float) -> float:
        dt = min(max(0.0, t - self.t0), self.duration)
        x = self.x0 + self.v0 * dt + 0.5 * self.a * dt * dt
        if self.ripple:
            w = 2 * math.pi / self.ripple_period
            x += self.v0 * self.ripple * (1 - math.cos(w * dt)) / w
        return x

    def velocity(self, t: float) -> float:
        dt = min(max(0.0, t - self.t0), self.duration)
        v = self.v0 + self.a * dt
        if self.ripple:
            v += self.v0 * self.ripple * math.sin(2 * math.pi * dt / self.ripple_period)
        return v

    @property
    def t1(self) -> float:
        return self.t0 + self.duration


@dataclass
class AxisMechanics:
    """One motion axis with limits, speed and acceleration limits."""

    low: float
    high: float
    max_speed: float
    accel: float
    ripple: float = 0.0
    ripple_period: float = 3.0
    position0: float = 0.0
    segments: list[Segment] = field(default_factory=list)
    homed: bool = False
    limit_hit: bool = False
    backlash: float = 0.0
    encoder: float = 0.0

    def __post_init__(self) -> None:
        if not self.segments:
            self.segments = [Segment(0.0, self.position0, 0.0, 0.0, math.inf)]

    # ------------------------------------------------------------------ state
    def _segment(self, t: float) -> Segment:
        for seg in reversed(self.segments):
            if t >= seg.t0:
                return seg
        return self.segments[0]

    def position(self, t: float) -> float:
        return self._segment(t).position(t)

    def reported(self, t: float) -> float:
        """The motor position as the controller reports it: in whole encoder counts."""
        x = self.position(t)
        return round(x / self.encoder) * self.encoder if self.encoder else x

    def carriage(self, t: float) -> float:
        """Where the carriage is at ``t``: the motor position less half the backlash in the
        direction of the last motion; within the play after a reversal it stays where the
        reversal left it. At power-on the play is taken up in the + direction."""
        x = self.position(t)
        b = self.backlash
        if not b:
            return x
        direction, x_rev = self._last_reversal(t)
        if direction * (x - x_rev) < b:
            return x_rev + direction * b / 2
        return x - direction * b / 2

    def _last_reversal(self, t: float) -> tuple[float, float]:
        """(direction of the last motion before ``t``, motor position where that run of motion
        began after the previous opposite one); (+1, -inf) when every motion so far went +
        (the play taken up at power-on)."""
        direction = 0.0
        x_rev = -math.inf
        reversed_ = False
        for seg in reversed([s for s in self.segments if s.t0 <= t]):
            d = (
                math.copysign(1.0, seg.v0)
                if seg.v0
                else (math.copysign(1.0, seg.a) if seg.a else 0.0)
            )
            if d == 0.0:
                continue
            if direction == 0.0:
                direction = d
            elif d != direction:
                reversed_ = True
                break
            x_rev = seg.x0
        if direction == 0.0 or (direction > 0 and not reversed_):
            return 1.0, -math.inf
        return direction, x_rev

    def velocity(self, t: float) -> float:
        seg = self._segment(t)
        if t >= seg.t1:
            return 0.0
        return seg.velocity(t)

    def busy(self, t: float) -> bool:
        last = self.segments[-1]
        if last.duration == math.inf:
            return last.v0 != 0.0 or last.a != 0.0 or t < last.t0
        return t < last.t1

    def idle_at(self) -> float:
        """When the axis comes to rest (inf while a velocity move runs open-ended)."""
        last = self.segments[-1]
        if last.duration == math.inf and last.v0 == 0.0 and last.a == 0.0:
            return last.t0  # the final segment is the rest itself
        return last.t1

    # ------------------------------------------------------------------ commands
    def _truncate(self, t: float) -> tuple[float, float]:
        x, v = self.position(t), self.velocity(t)
        self.segments = [s for s in self.segments if s.t0 < t]
        if self.segments:
            s = self.segments[-1]
            s.duration = max(0.0, t - s.t0)
        return x, v

    def _stop_from(self, t: float, x: float, v: float) -> tuple[float, float]:
        """Append a deceleration to rest from (x, v) at t; returns (t_rest, x_rest)."""
        if v == 0.0:
            return t, x
        a = -math.copysign(self.accel, v)
        dur = abs(v) / self.accel
        self.segments.append(Segment(t, x, v, a, dur))
        return t + dur, x + v * dur + 0.5 * a * dur * dur

    def _rest(self, t: float, x: float) -> None:
        self.segments.append(Segment(t, x, 0.0, 0.0, math.inf))

    def stop(self, t: float) -> None:
        x, v = self._truncate(t)
        t1, x1 = self._stop_from(t, x, v)
        self._rest(t1, x1)

    def halt(self, t: float) -> None:
        """Emergency stop: at rest where it is at ``t``, without a deceleration ramp (an
        idealisation of a hard stop: the real one skids a few microsteps)."""
        x, _ = self._truncate(t)
        self._rest(t, x)

    def move_abs(
        self, t: float, target: float, speed: float | None = None, ripple: bool = False
    ) -> float:
        """Plan a trapezoidal move to ``target``; returns the arrival time."""
        if not self.low <= target <= self.high:
            raise ValueError(f"target {target:.4f} outside travel [{self.low}, {self.high}]")
        speed = min(abs(speed or self.max_speed), self.max_speed)
        x, v = self._truncate(t)
        t, x = self._stop_from(t, x, v)
        dist = target - x
        if dist == 0.0:
            self._rest(t, x)
            return t
        sgn = math.copysign(1.0, dist)
        d = abs(dist)
        t_acc = speed / self.accel
        d_acc = 0.5 * self.accel * t_acc * t_acc
        if 2 * d_acc >= d:  # triangular profile
            t_acc = math.sqrt(d / self.accel)
            vpk = self.accel * t_acc
            self.segments.append(Segment(t, x, 0.0, sgn * self.accel, t_acc))
            xm = x + sgn * 0.5 * self.accel * t_acc * t_acc
            self.segments.append(Segment(t + t_acc, xm, sgn * vpk, -sgn * self.accel, t_acc))
            t_end = t + 2 * t_acc
        else:
            t_cruise = (d - 2 * d_acc) / speed
            self.segments.append(Segment(t, x, 0.0, sgn * self.accel, t_acc))
            x1 = x + sgn * d_acc
            rip = self.ripple if ripple else 0.0
            n_periods = max(1, round(t_cruise / self.ripple_period))
            self.segments.append(
                Segment(t + t_acc, x1, sgn * speed, 0.0, t_cruise, rip, t_cruise / n_periods)
            )
            x2 = x1 + sgn * speed * t_cruise
            self.segments.append(
                Segment(t + t_acc + t_cruise, x2, sgn * speed, -sgn * self.accel, t_acc)
            )
            t_end = t + 2 * t_acc + t_cruise
        self._rest(t_end, target)
        return t_end

    def move_vel(self, t: float, speed: float) -> None:
        """Constant-speed move (sign is direction) until stopped or a travel limit."""
        if speed == 0.0:
            self.stop(t)
            return
        speed = math.copysign(min(abs(speed), self.max_speed), speed)
        limit = self.high if speed > 0 else self.low
        # a velocity move is a position move to the limit at that speed, without ripple
        self.move_abs(t, limit, abs(speed), ripple=True)

    @property
    def home_position(self) -> float:
        """A linear axis homes against its low end; an endless (rotary) one to its index at 0."""
        return self.low if self.low > -1e6 else 0.0

    def home(self, t: float) -> float:
        arrival = self.move_abs(t, self.home_position)
        self.homed = True
        return arrival
