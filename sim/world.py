"""The simulated station's physical world: wafer, substrate, nozzle, vacuum, cameras, truth.

Geometry (machine frame, mm; angles deg CCW from above):

- axis readings x, y are where the drives say the head is; the true theta (nozzle) axis is at
  ``x + y * tan(skew), y`` (gantry non-squareness);
- the nozzle tip sits at the theta axis plus the run-out vector turned by theta;
- the top camera's optical axis is the true theta axis plus the true camera offset;
- the bottom camera's reticle cross is fixed to the frame at its configured position, where
  the camera's optical axis is on a cold machine; the thermal model moves the axis away.

Physics rules, checked on every :meth:`World.tick` and at every IO event:

- pick: vacuum on, z within ``z_tolerance`` of ``pick_z`` and the tip within
  ``capture_radius`` of a die's centre: the die rides on the nozzle, keeping its true pose
  relative to the theta axis (it turns with theta about that axis);
- a die the fault board lists as missing vanishes when picked (fault ``die_missing``);
- vacuum off (or blow on) with a die at ``place_z``: the die lies where it is now ("placed"),
  on the nearest free site within ``site_capture`` if any; vacuum off elsewhere: "dropped"
  (fault ``drop``); vacuum too weak to hold (leak, low supply): dropped (fault ``drop``);
- X or Y motion while z is below ``safe_z``: fault ``crash`` (once per episode);
- fault ``vacuum_stuck``: a release at ``place_z`` (vacuum off, or blow on) does not release:
  the die stays on the nozzle, rides up with Z, and the nozzle vacuum keeps reading the
  sealed level, as with a sticking valve. Switching the vacuum on again (the valve works
  again) or a later release that is not stuck (vacuum off again after on, or blow) ends it;
- fault ``place_slip``: a die released at ``place_z`` lands offset by (dx, dy) mm and dtheta
  deg in the machine frame from where it would have landed; the site it lands on (if any)
  and the cameras take the slipped pose.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sim import render
from sim.clock import Clock
from sim.faults import FaultBoard
from sim.imperfections import Imperfections, draw_imperfections, true_head
from sim.magazine import ExchangeRefusedError, Magazine, WaferSlot, wafer_ids
from sim.physics import optics
from sim.physics.slip import DieHandling
from sim.physics.tape import TapeStretch
from sim.physics.thermal import Thermal
from sim.render_bottom import BottomRenderer, BottomScene
from sim.render_top import FaceUpDies, TopRenderer, TopScene
from sim.substrate import Site, Strip, make_strip
from sim.truth import TruthWriter
from sim.wafer import Die, grid_centre, make_dies, nominal_centre
from sim.world_config import WorldConfig

_MOTION_EPS = 1e-6  # mm or mm/s: below this an axis counts as standing still


class AxisState(Protocol):
    """One axis as the world sees it: position and velocity at machine time ``t`` (s), in
    machine units (mm, or deg for theta)."""

    def position(self, t: float) -> float: ...

    def velocity(self, t: float) -> float: ...

    def planned_position(self, t: float) -> float:
        """Where the drive's profile has the axis at ``t``: the position without the
        structure's ringing and the backlash (a crash is a move, not a vibration)."""
        ...


class WorldError(ValueError):
    """A bad argument to a world method (unknown camera or light, level out of range)."""


class WorldInterlockError(WorldError):
    """A command the machine refuses in its present state (e.g. a wafer exchange with the
    nozzle down)."""


@runtime_checkable
class PeakSpeed(Protocol):
    """An axis that knows the peak speed of its latest motion (units/s)."""

    def last_peak_speed(self) -> float: ...


class World:
    """Wafer, substrate, nozzle and cameras with their ground truth; thread-safe."""

    def __init__(self, config: WorldConfig, clock: Clock, axes: Mapping[str, AxisState],
                 faults: FaultBoard, seed: int, truth_out: str | None = None,
                 axis_truth: Callable[[], dict[str, Any]] | None = None,
                 profile: str = "") -> None:
        missing = {"x", "y", "z", "theta"} - set(axes)
        if missing:
            raise WorldError(f"axes: missing {', '.join(sorted(missing))}")
        self.config = config
        self.clock = clock
        self.axes = axes
        self.faults = faults
        self.seed = seed
        self.imperfections: Imperfections = draw_imperfections(config, seed)
        self._lock = threading.RLock()
        self.profile = profile
        self._axis_truth = axis_truth
        self.thermal = Thermal(config.thermal, np.random.default_rng([seed, 10]), clock.now())
        self.handling = DieHandling(config.pick, config.place,
                                    np.random.default_rng([seed, 11]))
        self._tapes: dict[int, TapeStretch] = {}
        self.magazine = Magazine(config.magazine, self._make_wafers(seed))
        self._dies = [d for slot in self.magazine.slots.values() for d in slot.dies]
        self._by_id = {d.id: d for d in self._dies}
        self._strip: Strip | None = make_strip(config.substrate, 1, seed)
        self._strip_number = 1
        self._sites: dict[str, Site] = {s.id: s for s in self._strip.sites}
        self._events: list[dict[str, Any]] = []
        self._carried: Die | None = None
        self._vacuum = False
        self._blow = False
        self._stuck = False  # the vacuum valve is stuck open: the carried die stays held
        self._lights = {"top": config.lights.top, "bottom": config.lights.bottom}
        self._index_started: float | None = None
        self._index_done = True
        self._p_start = 0.0
        self._t_start = clock.now()
        self._target = 0.0
        self._rng = np.random.default_rng([seed, 5])
        self._last_xy: tuple[float, float] | None = None
        self._last_low = False
        self._crash_active = False
        self._frames = {"top": 0, "bottom": 0}
        self._top = TopRenderer(self.imperfections.top, config)
        self._bottom = BottomRenderer(self.imperfections.bottom, config)
        cams = {"top": config.top_camera, "bottom": config.bottom_camera}
        self._noise = {name: render.NoiseBank((c.height, c.width), c.noise_sigma,
                                              np.random.default_rng([seed, 4, i]))
                       for i, (name, c) in enumerate(cams.items())}
        o = config.optics
        self._light_maps = {
            name: optics.vignette((c.height, c.width), falloff) if o.enabled else None
            for (name, c), falloff in zip(cams.items(), (o.top_falloff, o.bottom_falloff),
                                          strict=True)}
        self._truth = TruthWriter(truth_out) if truth_out else None
        self._truth_version = 0
        self._face_up_cache: tuple[int, FaceUpDies] | None = None
        self._closed = False
        faults.on_fault(self._on_fault)
        self._write_truth()

    def _make_wafers(self, seed: int) -> list[WaferSlot]:
        """Every wafer of the magazine with its dies (slot 1 drawn exactly as a single wafer
        always was), tape stretch and pose on the chuck."""
        cfg, mag = self.config.wafer, self.config.magazine
        pose_rng = np.random.default_rng([seed, 13])
        centre = grid_centre(cfg)
        radius = cfg.pitch * math.hypot(cfg.rows - 1, cfg.cols - 1) / 2.0
        slots: list[WaferSlot] = []
        for k, wid in enumerate(wafer_ids(cfg.id, mag.wafers), start=1):
            n = pose_rng.standard_normal(4)  # always drawn: later wafers never shift
            slot = WaferSlot(k, wid, centre,
                             (mag.offset_sigma * float(n[0]), mag.offset_sigma * float(n[1])),
                             mag.rotation_sigma * float(n[2]), mag.height_sigma * float(n[3]))
            rng = np.random.default_rng([seed, 1] if k == 1 else [seed, 1, k])
            slot.dies = make_dies(cfg.model_copy(update={"id": wid}), rng)
            tape = TapeStretch(self.config.tape, np.random.default_rng([seed, 12, k]), radius)
            self._tapes[k] = tape
            for die in slot.dies:
                if self.config.tape.enabled:
                    nx, ny = nominal_centre(cfg, die.row, die.col)
                    dx, dy, da = tape.displace(nx - centre[0], ny - centre[1])
                    die.x, die.y, die.angle = die.x + dx, die.y + dy, die.angle + da
                die.x, die.y = slot.place(die.x, die.y)
                if slot.rotation_deg:
                    die.angle += slot.rotation_deg
            slots.append(slot)
        return slots

    def _loaded_wafer(self) -> WaferSlot | None:
        return self.magazine.slots.get(self.magazine.loaded)

    # --- geometry ---------------------------------------------------------------------------
    def readings(self, t: float) -> dict[str, float]:
        """Axis readings (mm, deg) at machine time ``t``."""
        return {name: float(self.axes[name].position(t)) for name in ("x", "y", "z", "theta")}

    def head(self, t: float) -> tuple[float, float]:
        """True theta-axis (nozzle axis) position, mm, at ``t`` (thermal scale included)."""
        x, y = self.axes["x"].position(t), self.axes["y"].position(t)
        if self.thermal.config.enabled:
            sx, sy = self.thermal.axis_scale(t)
            x, y = x * sx, y * sy
        return true_head(self.imperfections, x, y)

    def tip(self, t: float) -> tuple[float, float]:
        """True nozzle-tip centre, mm, at ``t``."""
        hx, hy = self.head(t)
        imp = self.imperfections
        a = math.radians(self.axes["theta"].position(t) + imp.runout_phase_deg)
        return (hx + imp.runout_radius * math.cos(a), hy + imp.runout_radius * math.sin(a))

    def top_camera_axis(self, t: float) -> tuple[float, float]:
        """True machine position (mm) of the top camera's optical axis at ``t``."""
        hx, hy = self.head(t)
        ox, oy = self.imperfections.camera_offset
        if self.thermal.config.enabled:
            dx, dy = self.thermal.camera_offset(t)
            ox, oy = ox + dx, oy + dy
        return (hx + ox, hy + oy)

    def bottom_camera_position(self, t: float) -> tuple[float, float]:
        """True position (mm) of the up-looking camera's optical axis at ``t``."""
        px, py = self.config.bottom_camera.position
        if self.thermal.config.enabled:
            dx, dy = self.thermal.bottom_camera(t)
            px, py = px + dx, py + dy
        return (px, py)

    def _carried_pose(self, die: Die, t: float) -> tuple[float, float, float]:
        if die.rel is None:
            return (die.x, die.y, die.angle)
        hx, hy = self.head(t)
        theta = self.axes["theta"].position(t)
        a = math.radians(theta)
        dx, dy, da = die.rel
        return (hx + math.cos(a) * dx - math.sin(a) * dy,
                hy + math.sin(a) * dx + math.cos(a) * dy, theta + da)

    # --- IO board side ----------------------------------------------------------------------
    def set_vacuum(self, on: bool) -> None:
        """Vacuum valve: on may pick a die, off releases a carried one (place or drop)."""
        with self._lock:
            now = self.clock.now()
            was_on, self._vacuum = self._vacuum, bool(on)
            if on:
                self._stuck = False  # the valve works again: vacuum on
                self._try_pick(now)
            elif self._carried is not None and not (self._stuck and not was_on):
                self._release(now, "vacuum off")
            self._update_target(now)

    def set_blow(self, on: bool) -> None:
        """Blow-off valve: blowing releases a carried die like vacuum off does."""
        with self._lock:
            now = self.clock.now()
            was_on, self._blow = self._blow, bool(on)
            if on and not was_on and self._carried is not None:
                self._release(now, "blow-off")
            self._update_target(now)

    @property
    def vacuum(self) -> bool:
        return self._vacuum

    @property
    def blow(self) -> bool:
        return self._blow

    def set_light(self, which: str, level: int) -> None:
        """Light intensity 0..255 of ``which`` ("top" | "bottom")."""
        if which not in self._lights:
            raise WorldError(f"light must be 'top' or 'bottom', got {which!r}")
        if not 0 <= int(level) <= 255:
            raise WorldError(f"light level must be 0..255, got {level}")
        with self._lock:
            self._lights[which] = int(level)

    def light(self, which: str) -> int:
        return self._lights[which]

    def start_index(self) -> None:
        """Start bringing the next substrate strip (``index_time`` s); the current one leaves."""
        with self._lock:
            if self._index_started is not None:
                return
            now = self.clock.now()
            self._index_started = now
            self._index_done = False
            if self._strip is not None:
                for site in self._strip.sites:
                    site.present = False
            self._strip = None
            self._event(now, "index", f"strip {self._strip_number} leaves")
            self._write_truth()  # its placed dies leave the cameras' view with it

    @property
    def indexing(self) -> bool:
        return self._index_started is not None

    @property
    def index_done(self) -> bool:
        """True once the last index finished (and before any index). Read under the world's
        lock: a tick that finishes an index writes the truth file before it lets go, so a
        client told "done" finds the new strip in the truth."""
        with self._lock:
            return self._index_done

    def temperature_c(self) -> float:
        """The machine temperature sensor's reading now, deg C."""
        with self._lock:
            return self.thermal.reading(self.clock.now())

    def start_wafer_exchange(self, slot: int) -> None:
        """Start bringing magazine ``slot``'s wafer onto the chuck (0: unload only).

        Raises WorldError for a slot the magazine lacks; WorldInterlockError while an exchange
        runs or the nozzle is below ``safe_z``."""
        with self._lock:
            now = self.clock.now()
            if self.axes["z"].position(now) < self.config.nozzle.safe_z:
                raise WorldInterlockError("WAFER refused: nozzle below safe z")
            try:
                started = self.magazine.start(slot, now)
            except ExchangeRefusedError as exc:
                raise WorldInterlockError(f"WAFER refused: {exc}") from exc
            except ValueError as exc:
                raise WorldError(str(exc)) from exc
            if started:
                self._event(now, "wafer", f"exchange to slot {slot} started")
                self._write_truth()  # the wafer leaves the camera's view

    @property
    def wafer_slot(self) -> int:
        """The magazine slot last asked for (1 at power-up)."""
        return self.magazine.requested

    @property
    def wafer_done(self) -> bool:
        """True once the last wafer exchange finished (and before any); under the world's
        lock, like :attr:`index_done`."""
        with self._lock:
            return self.magazine.done

    def vacuum_kpa(self) -> float:
        """Nozzle vacuum sensor reading, kPa below ambient (>= 0), with noise."""
        with self._lock:
            now = self.clock.now()
            self._update_target(now)
            value = self._pressure(now) + self.config.vacuum.noise_kpa * self._rng.standard_normal()
            return max(0.0, float(value))

    def supply_kpa(self) -> float:
        """Vacuum supply reading, kPa below ambient, with noise."""
        with self._lock:
            noise = self.config.vacuum.noise_kpa * self._rng.standard_normal()
            return max(0.0, float(self._supply() + noise))

    # --- physics ------------------------------------------------------------------------------
    def tick(self) -> None:
        """Advance the world to the clock's now: index progress, picks, drops, crashes."""
        with self._lock:
            if self._closed:
                return
            now = self.clock.now()
            self._check_index(now)
            if self.magazine.advance(now):
                self._event(now, "wafer", f"slot {self.magazine.loaded} on the chuck"
                            if self.magazine.loaded else "chuck empty")
                self._write_truth()
            self._update_target(now)
            if self._carried is not None and self._vacuum and self._target < \
                    self.config.vacuum.hold_kpa:
                self._release(now, "vacuum too weak to hold the die", force_drop=True)
            if self._vacuum and self._carried is None:
                self._try_pick(now)
            self._check_crash(now)

    def _check_index(self, now: float) -> None:
        started = self._index_started
        if started is None or now < started + self.config.substrate.index_time:
            return
        self._strip_number += 1
        self._strip = make_strip(self.config.substrate, self._strip_number, self.seed)
        for site in self._strip.sites:
            self._sites[site.id] = site
        self._index_started = None
        self._index_done = True
        self._event(now, "index", f"strip {self._strip_number} in place")
        self._write_truth()

    def _check_crash(self, now: float) -> None:
        r = self.readings(now)
        # commanded XY motion with the nozzle low is a crash; the frame's ringing inside the
        # drives' in-position window after a move (realistic profile) is not
        xy = (self.axes["x"].planned_position(now), self.axes["y"].planned_position(now))
        low = r["z"] < self.config.nozzle.safe_z
        moving = (abs(self.axes["x"].velocity(now)) > _MOTION_EPS
                  or abs(self.axes["y"].velocity(now)) > _MOTION_EPS)
        if self._last_xy is not None:
            moving = moving or math.hypot(xy[0] - self._last_xy[0],
                                          xy[1] - self._last_xy[1]) > _MOTION_EPS
        last_low = self._last_low if self._last_xy is not None else low
        self._last_xy, self._last_low = xy, low
        if low and last_low and moving:
            if not self._crash_active:
                self._crash_active = True
                self._event(now, "crash",
                            f"XY motion with z = {r['z']:.3f} below safe "
                            f"{self.config.nozzle.safe_z} at x = {r['x']:.3f}, y = {r['y']:.3f}")
                self._write_truth()
        elif not low:
            self._crash_active = False

    def _at(self, z: float, height: float) -> bool:
        return abs(z - height) <= self.config.nozzle.z_tolerance

    def _try_pick(self, now: float) -> None:
        if self._carried is not None or self._blow:
            return
        cfg = self.config
        if not self._at(self.axes["z"].position(now), cfg.nozzle.pick_z):
            return
        if self._hold_level(with_die=True) < cfg.vacuum.hold_kpa:
            return
        tx, ty = self.tip(now)
        best: Die | None = None
        best_d = cfg.nozzle.capture_radius
        for die in self._dies_near(tx, ty) if self.magazine.done else []:
            if die.state != "on_wafer" or die.missing:
                continue
            d = math.hypot(die.x - tx, die.y - ty)
            if d <= best_d:
                best, best_d = die, d
        if best is None:
            return
        if best.id in self.faults.missing_dies:
            best.missing = True
            self._event(now, "die_missing", f"die {best.id} was not there at pick")
            self._write_truth()
            return
        hx, hy = self.head(now)
        theta = self.axes["theta"].position(now)
        a = math.radians(-theta)
        dx, dy = best.x - hx, best.y - hy
        err = self.handling.pick(best.id)
        if err is not None:
            dx, dy = dx + err.dx, dy + err.dy
            best.tilt = (err.tilt_deg, err.tilt_azimuth_deg)
        best.rel = (math.cos(a) * dx - math.sin(a) * dy, math.sin(a) * dx + math.cos(a) * dy,
                    best.angle - theta + (err.dtheta if err is not None else 0.0))
        best.state = "on_nozzle"
        self._carried = best
        self._update_target(now)
        self._write_truth()

    def _dies_near(self, x: float, y: float) -> list[Die]:
        """Dies of the wafer on the chuck whose grid cell is within one pitch of (x, y)
        (dies stay near their cell)."""
        w = self.config.wafer
        wafer = self._loaded_wafer()
        if wafer is None:
            return []
        x, y = wafer.unplace(x, y)
        col = round((x - w.origin[0]) / w.pitch)
        row = round((w.origin[1] - y) / w.pitch)
        return [wafer.dies[r * w.cols + c]
                for r in range(max(row - 1, 0), min(row + 2, w.rows))
                for c in range(max(col - 1, 0), min(col + 2, w.cols))]

    def _release(self, now: float, why: str, force_drop: bool = False) -> None:
        die = self._carried
        if die is None:
            return
        z = self.axes["z"].position(now)
        at_place = not force_drop and self._at(z, self.config.nozzle.place_z)
        if at_place and self.faults.take_vacuum_stuck():
            self._stuck = True
            self._event(now, "vacuum_stuck", f"die {die.id} stayed on the nozzle at place "
                                             f"({why}: the vacuum valve stuck)")
            self._update_target(now)
            self._write_truth()
            return
        self._stuck = False
        x, y, angle = self._carried_pose(die, now)
        die.rel = None
        die.tilt = None
        self._carried = None
        if at_place:
            z_axis = self.axes["z"]
            speed = z_axis.last_peak_speed() if isinstance(z_axis, PeakSpeed) else 0.0
            error = self.handling.place(die.id, speed)
            if error is not None:
                x, y, angle = x + error[0], y + error[1], angle + error[2]
        slip = self.faults.take_place_slip() if at_place else None
        if slip is not None:
            x, y, angle = x + slip[0], y + slip[1], angle + slip[2]
            self._event(now, "place_slip", f"die {die.id} slipped at place by dx = {slip[0]} mm, "
                                           f"dy = {slip[1]} mm, dtheta = {slip[2]} deg to "
                                           f"x = {x:.4f}, y = {y:.4f}, angle = {angle:.4f}")
        die.x, die.y, die.angle = x, y, angle
        if at_place:
            die.state = "placed"
            site = self._site_under(x, y)
            if site is not None:
                die.site = site.id
                site.die = die.id
                site.die_pose = {"x": x, "y": y, "angle": angle}
        else:
            die.state = "dropped"
            self._event(now, "drop", f"die {die.id} dropped ({why}) at z = {z:.3f}, "
                                     f"x = {x:.3f}, y = {y:.3f}")
        self._update_target(now)
        self._write_truth()

    def _site_under(self, x: float, y: float) -> Site | None:
        if self._strip is None:
            return None
        best: Site | None = None
        best_d = self.config.substrate.site_capture
        for site in self._strip.sites:
            d = math.hypot(site.x - x, site.y - y)
            if site.die is None and d <= best_d:
                best, best_d = site, d
        return best

    # --- vacuum model ---------------------------------------------------------------------
    def _supply(self) -> float:
        supply = self.faults.vacuum_supply_kpa
        return self.config.vacuum.supply_kpa if supply is None else float(supply)

    def _hold_level(self, with_die: bool) -> float:
        v = self.config.vacuum
        base = v.sealed_kpa if with_die else v.open_kpa
        level = base * self._supply() / v.supply_kpa if v.supply_kpa > 0 else 0.0
        return max(0.0, level - float(self.faults.vacuum_leak_kpa))

    def _update_target(self, now: float) -> None:
        target = 0.0
        if self._stuck and self._carried is not None:
            target = self._hold_level(with_die=True)  # the stuck valve still holds the die
        elif self._vacuum and not self._blow:
            target = self._hold_level(with_die=self._carried is not None)
        if target != self._target:
            self._p_start = self._pressure(now)
            self._t_start = now
            self._target = target

    def _pressure(self, now: float) -> float:
        tau = self.config.vacuum.time_constant
        decay = math.exp(-max(0.0, now - self._t_start) / tau)
        return self._target + (self._p_start - self._target) * decay

    # --- cameras ------------------------------------------------------------------------------
    def grab(self, camera: str) -> tuple[np.ndarray, dict[str, Any]]:
        """Expose ``camera`` ("top" | "bottom") now: (uint8 image (h, w), meta)."""
        if camera not in self._frames:
            raise WorldError(f"camera must be 'top' or 'bottom', got {camera!r}")
        cam_cfg = self.config.top_camera if camera == "top" else self.config.bottom_camera
        t0 = self.clock.now()
        exposure = cam_cfg.exposure
        t_mid, t_end = t0 + exposure / 2.0, t0 + exposure
        with self._lock:
            self._frames[camera] += 1
            seq = self._frames[camera]
            light = self._lights[camera] / 255.0
            scene = self._top_scene(t_mid) if camera == "top" else self._bottom_scene(t_mid)
            noise = self._noise[camera].take()
        if isinstance(scene, TopScene):
            start, end = self.top_camera_axis(t0), self.top_camera_axis(t_end)
            model = self.imperfections.top
        else:
            start, end = self.tip(t0), self.tip(t_end)
            model = self.imperfections.bottom
        motion = model.linear() @ np.array([end[0] - start[0], end[1] - start[1]])
        moving = any(abs(self.axes[a].velocity(t)) > _MOTION_EPS
                     for a in (("x", "y") if camera == "top" else ("x", "y", "theta"))
                     for t in (t0, t_end))
        blur = optics.combine_blur(cam_cfg.blur_sigma, self._defocus(camera, scene, t_mid))
        with render.buffers():
            if isinstance(scene, TopScene):
                reflectance = self._top.render(scene, cam_cfg.supersample)
            else:
                reflectance = self._bottom.render(scene, cam_cfg.supersample)
            image = render.finish(reflectance, light, cam_cfg.gain, blur,
                                  (float(motion[0]), float(motion[1])),
                                  noise if cam_cfg.noise_sigma > 0 else None,
                                  self._light_maps[camera], cam_cfg.supersample)
        meta = {"camera": camera, "seq": seq, "timestamp": t0, "exposure": exposure,
                "moving": moving, "light": round(light * 255)}
        return image, meta

    def _face_up(self) -> FaceUpDies:
        """Dies lying face up in view (on the wafer, placed on a strip still present, dropped),
        rebuilt after state changes."""
        version = self._truth_version
        if self._face_up_cache is not None and self._face_up_cache[0] == version:
            return self._face_up_cache[1]
        on_chuck = self._loaded_wafer()
        chuck_id = on_chuck.id if on_chuck is not None and self.magazine.done else None
        face_up = [d for d in self._dies
                   if (d.state == "on_wafer" and not d.missing and d.wafer == chuck_id)
                   or d.state == "dropped"
                   or (d.state == "placed" and self._on_present_site(d))]
        if face_up:
            dies = FaceUpDies(np.array([[d.x, d.y] for d in face_up]),
                              np.array([d.angle for d in face_up]),
                              np.array([d.bad for d in face_up]),
                              np.array([d.state == "on_wafer" for d in face_up]))
        else:
            dies = FaceUpDies.none()
        self._face_up_cache = (version, dies)
        return dies

    def _on_present_site(self, die: Any) -> bool:
        """True unless the die was placed on a site whose strip has been indexed away."""
        site = self._sites.get(die.site) if die.site is not None else None
        return site is None or site.present

    def _top_scene(self, t: float) -> TopScene:
        dies = self._face_up()
        strip = self._strip
        if strip is not None:
            cross_xy = np.array([[s.x, s.y] for s in strip.sites])
            cross_angle = np.array([s.angle for s in strip.sites])
            outline: np.ndarray | None = strip.outline
        else:
            cross_xy, cross_angle, outline = np.zeros((0, 2)), np.zeros(0), None
        return TopScene(self.top_camera_axis(t), dies, outline, cross_xy, cross_angle)

    def _bottom_scene(self, t: float) -> BottomScene:
        die = self._carried
        camera = self.bottom_camera_position(t) if self.thermal.config.enabled else None
        return BottomScene(self.tip(t), self._carried_pose(die, t) if die is not None else None,
                           camera, die.tilt if die is not None else None)

    def _defocus(self, camera: str, scene: TopScene | BottomScene, t: float) -> float:
        """Extra blur sigma (px) of the surface in view, out of the camera's focal plane."""
        o = self.config.optics
        if not o.enabled:
            return 0.0
        if isinstance(scene, BottomScene):
            dz = self.axes["z"].position(t) - o.bottom_focus_z
            extra = optics.defocus_px(o, dz)
            if scene.tilt is not None:
                across = self.config.wafer.die_size / 2.0 * math.sin(math.radians(scene.tilt[0]))
                extra = optics.combine_blur(extra, optics.defocus_px(o, across))
            return extra
        return optics.defocus_px(o, self._surface_height(scene.centre))

    def _surface_height(self, xy: tuple[float, float]) -> float:
        """Height (mm, above the wafer plane) of the surface under the top camera at ``xy``."""
        wafer = self._loaded_wafer()
        w = self.config.wafer
        if wafer is not None and self.magazine.done:
            gx, gy = wafer.unplace(*xy)
            if (w.origin[0] - w.pitch <= gx <= w.origin[0] + w.cols * w.pitch
                    and w.origin[1] - w.rows * w.pitch <= gy <= w.origin[1] + w.pitch):
                return wafer.height
        strip = self._strip
        if strip is not None:
            lo, hi = strip.outline.min(axis=0), strip.outline.max(axis=0)
            if lo[0] <= xy[0] <= hi[0] and lo[1] <= xy[1] <= hi[1]:
                return self.config.optics.substrate_height
        return 0.0

    # --- truth ----------------------------------------------------------------------------------
    def _event(self, t: float, kind: str, detail: str) -> None:
        self._events.append({"t": round(t, 6), "kind": kind, "detail": detail,
                             "source": "world"})

    def _on_fault(self, entry: dict[str, Any]) -> None:
        with self._lock:
            self._write_truth()

    def truth(self) -> dict[str, Any]:
        """Ground truth now (schema of issue 4 plus extras), plain JSON-able data."""
        with self._lock:
            now = self.clock.now()
            dies = []
            for die in self._dies:
                entry = die.to_dict()
                if die.state == "on_nozzle":
                    x, y, angle = self._carried_pose(die, now)
                    entry.update(x=x, y=y, angle=angle)
                dies.append(entry)
            injected = [dict(e, source="injected") for e in list(self.faults.log)]
            faults = sorted(self._events_physical() + injected, key=lambda e: e["t"])
            tip = self.tip(now)
            head = self.head(now)
            return {
                "units": {"length": "mm", "angle": "deg", "time": "s (machine)"},
                "time": now,
                "seed": self.seed,
                "dies": dies,
                "sites": [s.to_dict() for s in self._sites.values()],
                "strip": {"current": self._strip_number if self._strip is not None else None,
                          "indexing": self._index_started is not None,
                          "index_done": self._index_done},
                "nozzle": {"axis": list(head), "tip": list(tip),
                           "carrying": self._carried.id if self._carried else None,
                           "vacuum": self._vacuum, "blow": self._blow,
                           "valve_stuck": self._stuck},
                "top_camera_axis": list(self.top_camera_axis(now)),
                "marks": {"fiducial": list(self.config.marks.fiducial),
                          "reticle": list(self.config.bottom_camera.position)},
                "imperfections": self._imperfections_truth(now),
                "wafer": {"loaded": self.magazine.loaded, "requested": self.magazine.requested,
                          "exchanging": self.magazine.busy},
                "faults": faults,
                "events": list(self._events),
            }

    def _imperfections_truth(self, now: float) -> dict[str, Any]:
        """The fixed imperfections plus every error model's exact parameters and draws."""
        out = self.imperfections.to_dict()
        cfg = self.config
        out["profile"] = self.profile
        out["axes"] = self._axis_truth() if self._axis_truth is not None else {}
        out["thermal"] = self.thermal.to_dict(now)
        out.update(self.handling.to_dict())
        out["tape"] = {"enabled": cfg.tape.enabled,
                       "wafers": {self.magazine.slots[k].id: t.to_dict()
                                  for k, t in self._tapes.items()}}
        out["optics"] = optics.to_dict(cfg.optics)
        out["magazine"] = self.magazine.to_dict()
        return out

    def _events_physical(self) -> list[dict[str, Any]]:
        return [e for e in self._events if e["kind"] not in ("index", "wafer")]

    def _write_truth(self) -> None:
        self._truth_version += 1  # every die state change comes through here
        if self._truth is not None and not self._closed:
            self._truth.write(self.truth())

    def close(self) -> None:
        """Write the final truth; later ticks do nothing."""
        with self._lock:
            if self._closed:
                return
            self._write_truth()
            self._closed = True
