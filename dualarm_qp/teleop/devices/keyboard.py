"""Keyboard teleoperation in the terminal: keys -> twist steps for one target at a time.

::

    dualarm-qp device keyboard [--host 127.0.0.1] [--port 5562] [--targets relative,reference]
    python -m dualarm_qp.teleop.devices.keyboard ...          # the same
    dualarm-qp teleop --keyboard                       # in the teleop process itself

Keys (printed by ``h``)::

    w / s   +x / -x        u / o   +roll  / -roll   (about x)
    a / d   +y / -y        i / k   +pitch / -pitch  (about y)
    r / f   +z / -z        j / l   +yaw   / -yaw    (about z)
    c       engage / disengage the clutch (takes the target)
    space   hold: the deadman, toggled (the goal holds still until pressed again)
    t       next target (disengages: press c to engage the new one)
    g       frame: the target's parent axes / its own axes
    v / b   close / open the gripper of the target's arm (relative: B's, reference: A's)
    + / -   faster / slower (x1.5)
    x       stop every axis now
    h, ?    this help          q   quit (Ctrl-C too)

A terminal reports key presses, not releases, so a key does not set a velocity that lasts: each
press moves its axis at the current speed for ``pulse`` s (0.15 by default), and the key's
auto-repeat keeps it moving while held. Let go and the motion stops within ``pulse``; an
isolated press is a step of ``speed * pulse`` (7.5 mm at 0.05 m/s). For a base target
(``base_a``/``base_b``: ``[vx, vy, wyaw]``), w/s, a/d and j/l drive x, y and yaw.

The gripper: ``v`` sets the command to 1 (closed), ``b`` to 0 (open), for the gripper the
selected pose target owns (``GRIPPER_ARM``); the controller moves it at the gripper's speed. Until
one of them is pressed for a target, its messages carry no ``gripper`` (a keyboard that engages
does not open a gripper someone else closed). Like the motion, it applies only while engaged.

The adapter sends the current state at ``--rate`` Hz (50) whether or not a key is down, so the
teleop side can tell a quiet keyboard (a zero twist) from a dead one (no messages: stale, hold).
The terminal goes to a raw mode through termios (no echo, no line buffering; Ctrl-C still
signals) and is restored on every exit path.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import sys
import threading
import time
from collections.abc import Callable, Iterable

from dualarm_qp.errors import DualArmError
from dualarm_qp.teleop.messages import BASE_TARGETS, GRIPPER_ARM, TARGETS

# key -> (axis of [vx, vy, vz, wx, wy, wz], sign)
MOTION_KEYS = {
    "w": (0, 1),
    "s": (0, -1),
    "a": (1, 1),
    "d": (1, -1),
    "r": (2, 1),
    "f": (2, -1),
    "u": (3, 1),
    "o": (3, -1),
    "i": (4, 1),
    "k": (4, -1),
    "j": (5, 1),
    "l": (5, -1),
}
GRIPPER_KEYS = {"v": 1.0, "b": 0.0}  # close, open
BASE_AXES = {0: 0, 1: 1, 5: 2}  # a base's [vx, vy, wyaw] from the 6-vector's axes
SPEED_STEP = 1.5
HELP = """keys: w/s a/d r/f: +-x +-y +-z   u/o i/k j/l: +-roll +-pitch +-yaw
      c: engage/disengage   space: hold (deadman) on/off   t: next target   g: frame
      v/b: close/open the gripper (relative: B's, reference: A's)
      +/-: faster/slower   x: stop   h: help   q: quit"""


class KeyboardTeleop:
    """The key mapping, without a terminal:
    [`press`][dualarm_qp.teleop.devices.keyboard.KeyboardTeleop.press] keys, read
    [`messages`][dualarm_qp.teleop.devices.keyboard.KeyboardTeleop.messages].

    Args:
        targets: the targets ``t`` cycles through (the first is selected at start).
        lin_speed, ang_speed: m/s and rad/s of a pressed key.
        pulse: s a key press keeps its axis moving.
    """

    def __init__(
        self,
        targets: Iterable[str] = ("relative", "reference"),
        lin_speed: float = 0.05,
        ang_speed: float = 0.3,
        pulse: float = 0.15,
    ):
        self.targets = tuple(targets)
        if not self.targets:
            raise DualArmError("argument 'targets' must name at least one target")
        bad = [t for t in self.targets if t not in TARGETS]
        if bad:
            raise DualArmError(f"argument 'targets': unknown {bad}; known: {TARGETS}")
        for name, x in (("lin_speed", lin_speed), ("ang_speed", ang_speed), ("pulse", pulse)):
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
                raise DualArmError(f"argument '{name}' must be a positive number, got {x!r}")
        self.index = 0
        self.lin_speed = float(lin_speed)
        self.ang_speed = float(ang_speed)
        self.pulse = float(pulse)
        self.clutch = False
        self.hold = False
        self.frame = "parent"
        self.quit = False
        self._until = [-math.inf] * 6  # when each axis's pulse ends
        self._sign = [0] * 6
        self._released: list[str] = []  # targets left by a switch: one clutch-off message each
        self.gripper: dict[str, float] = {}  # per pose target, once v or b was pressed for it

    @property
    def target(self) -> str:
        return self.targets[self.index]

    def press(self, key: str, now: float) -> str | None:
        """Apply one key pressed at ``now`` (s, any monotonic clock); returns a line for the
        user when something other than motion changed (None otherwise)."""
        if key in MOTION_KEYS:
            axis, sign = MOTION_KEYS[key]
            if self.target in BASE_TARGETS and axis not in BASE_AXES:
                return f"{key}: no such axis on a base (w/s a/d j/l)"
            if self._sign[axis] != sign:
                self._until[axis] = -math.inf  # the opposite key: stop that axis first
            self._sign[axis] = sign
            self._until[axis] = now + self.pulse
            return None
        if key == "c":
            self.clutch = not self.clutch
            self.stop()
            return f"{self.target}: {'engaged' if self.clutch else 'disengaged'}"
        if key == " ":
            self.hold = not self.hold
            self.stop()
            return "hold: the goal holds still" if self.hold else "hold off: moving again"
        if key == "t":
            old = self.target
            self._released.append(old)
            self.index = (self.index + 1) % len(self.targets)
            self.clutch = False
            self.stop()
            return f"target {self.target} (disengaged: c to engage)"
        if key == "g":
            self.frame = "target" if self.frame == "parent" else "parent"
            self.stop()
            return f"frame: {self.frame} axes"
        if key in GRIPPER_KEYS:
            if self.target not in GRIPPER_ARM:
                return f"{key}: a base has no gripper (t: a pose target)"
            self.gripper[self.target] = GRIPPER_KEYS[key]
            arm = GRIPPER_ARM[self.target].upper()
            word = "close" if GRIPPER_KEYS[key] else "open"
            return f"gripper {arm}: {word}" + ("" if self.clutch else " (c to engage first)")
        if key in ("+", "="):
            self.lin_speed *= SPEED_STEP
            self.ang_speed *= SPEED_STEP
            return f"speed {self.lin_speed:.3g} m/s, {self.ang_speed:.3g} rad/s"
        if key == "-":
            self.lin_speed /= SPEED_STEP
            self.ang_speed /= SPEED_STEP
            return f"speed {self.lin_speed:.3g} m/s, {self.ang_speed:.3g} rad/s"
        if key == "x":
            self.stop()
            return "stopped"
        if key in ("h", "?"):
            return HELP
        if key == "q":
            self.quit = True
            return "quit"
        return None

    def stop(self) -> None:
        """End every axis's pulse."""
        self._until = [-math.inf] * 6

    def twist(self, now: float) -> list[float]:
        """The twist at ``now``: ``[vx, vy, vz, wx, wy, wz]``, or ``[vx, vy, wyaw]`` for a base."""
        tw = [0.0] * 6
        for i in range(6):
            if now < self._until[i]:
                tw[i] = self._sign[i] * (self.lin_speed if i < 3 else self.ang_speed)
        if self.target in BASE_TARGETS:
            return [tw[0], tw[1], tw[5]]
        return tw

    def messages(self, now: float) -> list[dict]:
        """What to send now: a clutch-off for each target left since the last call, then the
        selected target's state (``InputClient.twist`` keywords)."""
        out = []
        for old in self._released:
            zero = [0.0] * (3 if old in BASE_TARGETS else 6)
            out.append(dict(target=old, twist=zero, clutch=False, deadman=False, frame=self.frame))
        self._released.clear()
        msg = dict(
            target=self.target,
            twist=self.twist(now),
            clutch=self.clutch,
            deadman=not self.hold,
            frame=self.frame,
        )
        if self.target in self.gripper:
            msg["gripper"] = self.gripper[self.target]
        out.append(msg)
        return out

    def describe(self) -> str:
        state = "engaged" if self.clutch else "disengaged"
        hold = ", hold" if self.hold else ""
        return f"keyboard: {self.target} {state}{hold}, {self.frame} axes"


def keys_of(data: bytes, state: list[int] | None = None) -> list[str]:
    """The plain keys in a chunk read from the terminal; escape sequences (arrows, function
    keys: ESC [ ... final byte) are skipped. ``state`` ([0]) carries a sequence across reads."""
    state = state if state is not None else [0]
    out = []
    for ch in data.decode("latin-1"):
        if state[0] == 1:  # after ESC
            state[0] = 2 if ch in "[O" else 0
            continue
        if state[0] == 2:  # inside a CSI/SS3 sequence until its final byte
            if "@" <= ch <= "~":
                state[0] = 0
            continue
        if ch == "\x1b":
            state[0] = 1
            continue
        out.append(ch.lower() if ch.isalpha() else ch)
    return out


@contextlib.contextmanager
def raw_terminal(fd: int):
    """The terminal at ``fd`` without echo or line buffering, reads returning at once (VMIN 0,
    VTIME 0); output processing and signals (Ctrl-C) as they were. Restored on exit."""
    import termios

    old = termios.tcgetattr(fd)
    new = termios.tcgetattr(fd)
    new[3] &= ~(termios.ICANON | termios.ECHO)
    new[6][termios.VMIN] = 0
    new[6][termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSADRAIN, new)
    try:
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def run(
    client,
    kb: KeyboardTeleop,
    fd: int,
    out: Callable[[str], None],
    rate: float = 50.0,
    duration: float | None = None,
    stop: threading.Event | None = None,
) -> None:
    """Read keys from ``fd`` and send ``kb``'s state through ``client`` at ``rate`` Hz until
    ``q``, ``duration``, ``stop`` or end of input; the last message disengages."""
    period = 1.0 / rate
    start = next_send = time.monotonic()
    esc = [0]
    try:
        while not kb.quit and not (stop is not None and stop.is_set()):
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            ready, _, _ = select.select([fd], [], [], max(0.0, next_send - now))
            if ready:
                data = os.read(fd, 64)
                if not data:
                    break  # end of input (the pty closed)
                now = time.monotonic()
                for key in keys_of(data, esc):
                    note = kb.press(key, now)
                    if note:
                        out(note)
            now = time.monotonic()
            if now >= next_send:
                for m in kb.messages(now):
                    client.twist(**m)
                next_send += period
                if next_send < now:
                    next_send = now + period
    finally:
        # Let go of the target: a clean release rather than a stale stream.
        client.release(kb.target, kb.frame)


class _Thread:
    def __init__(self, thread: threading.Thread, event: threading.Event, client):
        self.thread, self.event, self.client = thread, event, client

    def stop(self) -> None:
        self.event.set()
        self.thread.join(timeout=2.0)
        self.client.close()


def start_in_thread(
    host: str,
    port: int,
    token: str | None,
    targets: Iterable[str],
    on_quit: Callable[[], None] | None = None,
    device: str = "keyboard",
) -> _Thread:
    """Run the keyboard on this process's terminal in a thread (``dualarm-qp teleop
    --keyboard``); ``on_quit`` is called when the user presses ``q``. ``.stop()`` ends it and
    restores the terminal."""
    from dualarm_qp.teleop.input_client import InputClient

    targets = [t for t in targets if t in TARGETS]
    client = InputClient(host, port, token=token, device=device)
    kb = KeyboardTeleop(targets=targets)
    event = threading.Event()

    def body() -> None:
        fd = sys.stdin.fileno()

        def say(line: str) -> None:
            print(line, flush=True)

        say(HELP)
        try:
            with raw_terminal(fd):
                run(client, kb, fd, say, stop=event)
        finally:
            if kb.quit and on_quit is not None:
                on_quit()

    thread = threading.Thread(target=body, name="keyboard", daemon=True)
    thread.start()
    return _Thread(thread, event, client)


def main(args) -> int:
    """``dualarm-qp device keyboard`` (options: ``--help``)."""
    from dualarm_qp.teleop.input_client import InputClient

    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    kb = KeyboardTeleop(
        targets=targets, lin_speed=args.lin_speed, ang_speed=args.ang_speed, pulse=args.pulse
    )
    if not (math.isfinite(args.rate) and 1 <= args.rate <= 1000):
        raise DualArmError(f"argument '--rate' must be in [1, 1000] Hz, got {args.rate}")
    fd = sys.stdin.fileno()
    if not os.isatty(fd):
        raise DualArmError("the keyboard adapter needs a terminal on stdin")
    with InputClient(args.host, args.port, token=args.token, device=args.device) as client:
        print(f"keyboard -> {client.endpoint} as {args.device!r}; targets {', '.join(targets)}")
        print(HELP, flush=True)

        def say(line: str) -> None:
            print(line, flush=True)

        with raw_terminal(fd):
            run(client, kb, fd, say, rate=args.rate, duration=args.duration)
    return 0


if __name__ == "__main__":
    from dualarm_qp.tools.cli import main as cli_main

    sys.exit(cli_main(["device", "keyboard", *sys.argv[1:]]))
