"""A 3Dconnexion SpaceMouse as a velocity device for the input stream.

::

    pip install 'dualarm-qp[spacemouse]'      # hidapi
    dualarm-qp device spacemouse [--host 127.0.0.1] [--port 5562] [--lin-speed 0.1] ...
    python -m dualarm_qp.teleop.devices.spacemouse ...  # the same
    dualarm-qp device spacemouse --list       # the HID devices it would consider

Velocity mode: the puck's deflection is a twist for the selected target, sent at ``--rate``
Hz (50) as long as the adapter runs, a zero twist when the puck is at rest (it springs back:
the puck is its own dead-man, so ``deadman`` is always true; unplugging or killing the adapter
stops the stream, and the teleop side holds the goal once it is stale).

- Targets (``--targets``, ``relative,reference`` by default), switched by the **right button**
  (button 2): the relative target, moved in the axes of A's end-effector frame {2}, and A's
  world target (``reference``), moved in world axes. A switch disengages: press the left button
  to engage the new target.
- The **left button** (button 1) is the clutch: each press engages or disengages
  (``--clutch toggle``, default), or it is engaged only while held (``--clutch hold``).
- ``--gripper-button N`` (off by default): each press of button N toggles the gripper of the
  selected target's arm (relative: B's, reference: A's) between closed (1) and open (0); the
  first press closes. N = 2 (the right button,
  for two-button models) gives up switching targets: the first target stays selected. Until
  the first press, the messages carry no ``gripper``.

HID reports, parsed here (no driver needed; on Linux, the hidraw device must be readable, e.g.
a udev rule ``KERNEL=="hidraw*", ATTRS{idVendor}=="256f", MODE="0660", GROUP="plugdev"``, and
046d for older models):

- report 1: translation ``x, y, z`` as 3 int16 little-endian (6 bytes); newer devices (the
  SpaceMouse Wireless, Compact, Pro Wireless, Enterprise) send all 6 axes in report 1 (12
  bytes: translation then rotation) and no report 2;
- report 2: rotation ``rx, ry, rz``, 3 int16 LE;
- report 3: the buttons, a little-endian bitmask (bit 0: left / button 1, bit 1: right /
  button 2).

Scaling: each axis divided by ``--full-scale`` (350 counts: about the deflection limit of most
models) and clipped to [-1, 1]; a ``--deadband`` (0.1 of full scale) around zero is cut, and
the rest rescaled to start from 0 at its edge (no step); then times ``--lin-speed`` (m/s) for
translations, ``--ang-speed`` (rad/s) for rotations.

Axes: the device reports in its own frame, x to the right, y toward the user and z down (a
right-handed frame turned half a turn about x from the desk's). ``--axis-map`` picks, for
each output axis ``x, y, z, rx, ry, rz`` of the twist, a signed device axis; the default,
``x,-y,-z,rx,-ry,-rz``, gives the desk frame: x right, y away from the user, z up, rotations
right-handed about them. The twist is sent in the target's parent axes (``frame="parent"``):
for the relative target those of {2}, for the reference target the world's; so the desk's
axes are taken as those. Check the signs on your model once (push the puck away: +y) and
flip an entry of ``--axis-map`` if one disagrees.
"""

from __future__ import annotations

import math
import struct
import sys
import time
from collections.abc import Callable, Iterable, Sequence

from dualarm_qp.errors import DualArmError
from dualarm_qp.teleop.messages import BASE_TARGETS, GRIPPER_ARM, TARGETS

VENDORS = (0x046D, 0x256F)  # Logitech (older 3Dconnexion models), 3Dconnexion
# (vendor, product): model, for --list and for choosing a device when the HID usage is unknown
PRODUCTS = {
    (0x046D, 0xC603): "SpaceMouse Plus XT",
    (0x046D, 0xC605): "CadMan",
    (0x046D, 0xC606): "SpaceMouse Classic",
    (0x046D, 0xC621): "SpaceBall 5000",
    (0x046D, 0xC623): "SpaceTraveler",
    (0x046D, 0xC625): "SpacePilot",
    (0x046D, 0xC626): "SpaceNavigator",
    (0x046D, 0xC627): "SpaceExplorer",
    (0x046D, 0xC628): "SpaceNavigator for Notebooks",
    (0x046D, 0xC629): "SpacePilot Pro",
    (0x046D, 0xC62B): "SpaceMouse Pro",
    (0x256F, 0xC62E): "SpaceMouse Wireless (cable)",
    (0x256F, 0xC62F): "SpaceMouse Wireless (receiver)",
    (0x256F, 0xC631): "SpaceMouse Pro Wireless (cable)",
    (0x256F, 0xC632): "SpaceMouse Pro Wireless (receiver)",
    (0x256F, 0xC633): "SpaceMouse Enterprise",
    (0x256F, 0xC635): "SpaceMouse Compact",
    (0x256F, 0xC652): "3Dconnexion Universal Receiver",
}
USAGE_PAGE, USAGE = 0x01, 0x08  # Generic Desktop / Multi-axis Controller
AXES = ("x", "y", "z", "rx", "ry", "rz")
DEFAULT_AXIS_MAP = "x,-y,-z,rx,-ry,-rz"
CLUTCH_MODES = ("toggle", "hold")


def parse_axis_map(spec: str) -> list[tuple[int, int]]:
    """``"x,-y,-z,rx,-ry,-rz"`` -> per output axis ``(device axis index, sign)``; a clear error
    naming ``--axis-map`` otherwise. Translations must come from translations and rotations
    from rotations (a twist's halves have different units)."""
    parts = [p.strip() for p in str(spec).split(",")]
    if len(parts) != 6:
        raise DualArmError(f"argument '--axis-map' needs 6 entries (x,y,z,rx,ry,rz), got {spec!r}")
    out = []
    for i, p in enumerate(parts):
        sign = -1 if p.startswith("-") else 1
        name = p.lstrip("+-")
        if name not in AXES:
            raise DualArmError(f"argument '--axis-map': entry {i + 1} {p!r} is not one of {AXES}")
        j = AXES.index(name)
        if (j < 3) != (i < 3):
            raise DualArmError(
                f"argument '--axis-map': entry {i + 1} {p!r} maps a "
                f"{'rotation' if j >= 3 else 'translation'} to a "
                f"{'rotation' if i >= 3 else 'translation'}"
            )
        out.append((j, sign))
    if sorted(j for j, _ in out) != list(range(6)):
        raise DualArmError(f"argument '--axis-map': every device axis once, got {spec!r}")
    return out


class HidState:
    """The device's latest raw axes (counts, device frame) and button bitmask."""

    def __init__(self):
        self.axes = [0] * 6
        self.buttons = 0

    def feed(self, report: Sequence[int] | bytes) -> str | None:
        """Parse one HID report (report id first); returns what it updated: ``"axes"``
        (report 1 with 6 axes), ``"translation"``, ``"rotation"``, ``"buttons"``, or None for a
        report of another kind or too short (ignored: battery levels, LEDs...)."""
        data = bytes(report)
        if not data:
            return None
        rid = data[0]
        if rid == 1 and len(data) >= 13:
            self.axes[:] = struct.unpack_from("<6h", data, 1)
            return "axes"
        if rid == 1 and len(data) >= 7:
            self.axes[:3] = struct.unpack_from("<3h", data, 1)
            return "translation"
        if rid == 2 and len(data) >= 7:
            self.axes[3:] = struct.unpack_from("<3h", data, 1)
            return "rotation"
        if rid == 3 and len(data) >= 2:
            self.buttons = int.from_bytes(data[1:5], "little")
            return "buttons"
        return None


def shape(x: float, deadband: float) -> float:
    """A normalised deflection (clipped to [-1, 1]) with the deadband cut and the rest
    rescaled from 0 at its edge to 1 at full scale."""
    x = max(-1.0, min(1.0, x))
    a = abs(x)
    if a <= deadband:
        return 0.0
    return math.copysign((a - deadband) / (1.0 - deadband), x)


class SpaceMouseTeleop:
    """HID reports in ([`feed`][dualarm_qp.teleop.devices.spacemouse.SpaceMouseTeleop.feed]), input
    messages out ([`messages`][dualarm_qp.teleop.devices.spacemouse.SpaceMouseTeleop.messages]), no
    device needed.

    Args:
        targets: what the right button cycles through (the first at start).
        lin_speed, ang_speed: m/s and rad/s at full deflection.
        deadband: fraction of full scale cut around zero, in [0, 1).
        full_scale: counts of a full deflection.
        axis_map: see [the module docstring][dualarm_qp.teleop.devices.spacemouse]
            ([`parse_axis_map`][dualarm_qp.teleop.devices.spacemouse.parse_axis_map]).
        clutch: ``"toggle"`` (each left press engages or disengages) or ``"hold"``.
        gripper_button: the button (1-based, 2 to 32) whose press toggles the gripper, or 0
            (none).
    """

    def __init__(
        self,
        targets: Iterable[str] = ("relative", "reference"),
        lin_speed: float = 0.1,
        ang_speed: float = 0.5,
        deadband: float = 0.1,
        full_scale: float = 350.0,
        axis_map: str = DEFAULT_AXIS_MAP,
        clutch: str = "toggle",
        gripper_button: int = 0,
    ):
        if type(gripper_button) is not int or not (
            gripper_button == 0 or 2 <= gripper_button <= 32
        ):
            raise DualArmError(
                "argument '--gripper-button' must be a button number 2 to 32 (1 is the clutch) "
                f"or 0 (none), got {gripper_button!r}"
            )
        self.gripper_button = gripper_button
        self.gripper: dict[str, float] = {}  # per pose target, once the button was pressed
        self.targets = tuple(targets)
        if not self.targets:
            raise DualArmError("argument '--targets' must name at least one target")
        bad = [t for t in self.targets if t not in TARGETS]
        if bad:
            raise DualArmError(f"argument '--targets': unknown {bad}; known: {TARGETS}")
        for name, x in (
            ("--lin-speed", lin_speed),
            ("--ang-speed", ang_speed),
            ("--full-scale", full_scale),
        ):
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
                raise DualArmError(f"argument '{name}' must be a positive number, got {x!r}")
        if not (isinstance(deadband, (int, float)) and 0 <= deadband < 1):
            raise DualArmError(f"argument '--deadband' must be in [0, 1), got {deadband!r}")
        if clutch not in CLUTCH_MODES:
            raise DualArmError(f"argument '--clutch' must be one of {CLUTCH_MODES}, got {clutch!r}")
        self.lin_speed, self.ang_speed = float(lin_speed), float(ang_speed)
        self.deadband, self.full_scale = float(deadband), float(full_scale)
        self.axis_map = parse_axis_map(axis_map)
        self.clutch_mode = clutch
        self.hid = HidState()
        self.index = 0
        self.engaged = False
        self._buttons = 0
        self._released: list[str] = []
        self.notes: list[str] = []  # what changed, for the user

    @property
    def target(self) -> str:
        return self.targets[self.index]

    def feed(self, report: Sequence[int] | bytes) -> str | None:
        """One HID report; button presses act at once (clutch, mode)."""
        kind = self.hid.feed(report)
        if kind == "buttons":
            b, old = self.hid.buttons, self._buttons
            pressed = b & ~old
            self._buttons = b
            if self.clutch_mode == "hold":
                if bool(b & 1) != self.engaged:
                    self.engaged = bool(b & 1)
                    self.notes.append(f"{self.target}: {'engaged' if self.engaged else 'released'}")
            elif pressed & 1:
                self.engaged = not self.engaged
                self.notes.append(f"{self.target}: {'engaged' if self.engaged else 'disengaged'}")
            gbit = 1 << (self.gripper_button - 1) if self.gripper_button else 0
            if pressed & gbit:
                if self.target in GRIPPER_ARM:
                    value = 0.0 if self.gripper.get(self.target, 0.0) else 1.0
                    self.gripper[self.target] = value
                    arm = GRIPPER_ARM[self.target].upper()
                    self.notes.append(f"gripper {arm}: {'close' if value else 'open'}")
                else:
                    self.notes.append(f"{self.target}: a base has no gripper")
            if pressed & 2 and gbit != 2 and len(self.targets) > 1:
                self._released.append(self.target)
                self.index = (self.index + 1) % len(self.targets)
                self.engaged = self.clutch_mode == "hold" and bool(b & 1)
                self.notes.append(f"mode: {self.target} (left button engages)")
        return kind

    def twist(self) -> list[float]:
        """The twist the puck asks for now: ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s) in the
        desk frame (``--axis-map``), or ``[vx, vy, wyaw]`` for a base target."""
        raw = self.hid.axes
        out = []
        for i, (j, sign) in enumerate(self.axis_map):
            speed = self.lin_speed if i < 3 else self.ang_speed
            out.append(sign * speed * shape(raw[j] / self.full_scale, self.deadband))
        if self.target in BASE_TARGETS:
            return [out[0], out[1], out[5]]
        return out

    def messages(self) -> list[dict]:
        """What to send now (``InputClient.twist`` keywords): a clutch-off for a target just
        switched away from, then the selected target's state."""
        out = []
        for old in self._released:
            zero = [0.0] * (3 if old in BASE_TARGETS else 6)
            out.append(dict(target=old, twist=zero, clutch=False, deadman=False))
        self._released.clear()
        msg = dict(target=self.target, twist=self.twist(), clutch=self.engaged, deadman=True)
        if self.target in self.gripper:
            msg["gripper"] = self.gripper[self.target]
        out.append(msg)
        return out


# -- the device -------------------------------------------------------------------------------
def import_hid():
    """The ``hid`` module of hidapi, or a clear error saying how to install it."""
    try:
        import hid
    except ImportError as exc:
        raise DualArmError(
            f"the SpaceMouse adapter needs hidapi ({exc}): pip install 'dualarm-qp[spacemouse]'"
        ) from None
    if not hasattr(hid, "device") or not hasattr(hid, "enumerate"):
        raise DualArmError(
            "the 'hid' module found is not hidapi's (pip uninstall hid; pip install hidapi)"
        )
    return hid


def candidates(hid) -> list[dict]:
    """The HID interfaces that look like a SpaceMouse: a 3Dconnexion vendor id and either the
    multi-axis controller usage, or (backends that report no usage) a known product id."""
    out = []
    for d in hid.enumerate():
        vp = (d.get("vendor_id"), d.get("product_id"))
        if vp[0] not in VENDORS:
            continue
        usage = (d.get("usage_page"), d.get("usage"))
        if usage == (USAGE_PAGE, USAGE) or (usage == (0, 0) and vp in PRODUCTS):
            out.append(d)
    return out


def open_device(hid, path: str | None = None):
    """Open ``path`` (e.g. ``/dev/hidraw3``) or the first SpaceMouse found."""
    if path is None:
        found = candidates(hid)
        if not found:
            raise DualArmError(
                "no SpaceMouse found (is it plugged in, and is its hidraw device readable? "
                "--list shows what hidapi sees)"
            )
        path = found[0]["path"]
    dev = hid.device()
    try:
        dev.open_path(path if isinstance(path, bytes) else str(path).encode())
    except OSError as exc:
        raise DualArmError(f"argument '--path': cannot open {path!r}: {exc}") from None
    return dev


def run(
    client,
    mouse: SpaceMouseTeleop,
    read: Callable[[int], Sequence[int]],
    out: Callable[[str], None] = print,
    rate: float = 50.0,
    duration: float | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> int:
    """Feed reports from ``read(timeout_ms)`` (an empty report: nothing arrived) and send the
    state through ``client`` at ``rate`` Hz until ``duration`` or ``should_stop()``; the last
    message disengages. Returns the number of reports read."""
    period = 1.0 / rate
    start = next_send = time.monotonic()
    reports = 0
    try:
        while not (should_stop is not None and should_stop()):
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            if now < next_send:
                report = read(max(1, int((next_send - now) * 1e3)))
                if report:
                    reports += 1
                    mouse.feed(report)
                    for note in mouse.notes:
                        out(note)
                    mouse.notes.clear()
                continue
            for m in mouse.messages():
                client.twist(**m)
            next_send += period
            if next_send < now:
                next_send = now + period
    finally:
        client.release(mouse.target)
    return reports


def main(args) -> int:
    """``dualarm-qp device spacemouse`` (options: ``--help``)."""
    from dualarm_qp.teleop.input_client import InputClient

    hid = import_hid()
    if args.list:
        found = [d for d in hid.enumerate() if d.get("vendor_id") in VENDORS]
        for d in found:
            model = PRODUCTS.get((d["vendor_id"], d["product_id"]), d.get("product_string"))
            usage = f"usage {d.get('usage_page', 0):#x}/{d.get('usage', 0):#x}"
            print(f"{d['path']!r}: {d['vendor_id']:04x}:{d['product_id']:04x} {model} {usage}")
        if not found:
            # Silence would read as "listed nothing wrong"; say what was looked for, and exit 1.
            print(
                "no 3Dconnexion HID device found (vendor ids "
                + ", ".join(f"{v:04x}" for v in sorted(VENDORS))
                + "); is it plugged in, and may this user read /dev/hidraw*?",
                file=sys.stderr,
            )
            return 1
        return 0
    if not (math.isfinite(args.rate) and 1 <= args.rate <= 1000):
        raise DualArmError(f"argument '--rate' must be in [1, 1000] Hz, got {args.rate}")
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    mouse = SpaceMouseTeleop(
        targets=targets,
        lin_speed=args.lin_speed,
        ang_speed=args.ang_speed,
        deadband=args.deadband,
        full_scale=args.full_scale,
        axis_map=args.axis_map,
        clutch=args.clutch,
        gripper_button=args.gripper_button,
    )
    dev = open_device(hid, args.path)
    try:
        with InputClient(args.host, args.port, token=args.token, device=args.device) as client:
            print(
                f"spacemouse -> {client.endpoint} as {args.device!r}; target {mouse.target}; "
                f"left button: clutch ({args.clutch}), right button: next target",
                flush=True,
            )
            run(
                client,
                mouse,
                lambda ms: dev.read(64, ms),
                lambda s: print(s, flush=True),
                rate=args.rate,
                duration=args.duration,
            )
    finally:
        dev.close()
    return 0


if __name__ == "__main__":
    from dualarm_qp.tools.cli import main as cli_main

    sys.exit(cli_main(["device", "spacemouse", *sys.argv[1:]]))
