"""The direction of imports (docs/architecture.md), checked on the source with ``ast``.

Layers, each importing only from itself and the layers before it:

    flight software (mavquad, but its CLI)  <-  simulator (sitl)  <-  studies  <-  command line

and inside the simulator, rooms that do not see each other: the world (physics, wind) and the
emulated PX4 know nothing of one another or of MAVLink; the vehicle joins them; the MAVLink
endpoint wraps the vehicle. The controllers import nothing but their own types and the maths
(frames, vehicle, the array backend): no link, no simulator, no I/O.

Every import counts, including the ones inside functions (a lazy import is still a dependency).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mavquad", "sitl", "studies")
COMMAND_LINE = {"mavquad.cli", "mavquad.__main__", "sitl.cli", "sitl.__main__"}
LAYERS = ("flight software", "simulator", "studies", "command line")

#: Inside the simulator: what each room may import from ``sitl`` (besides the lower layers).
SITL_ROOMS = {
    "sitl.world": {"sitl.world"},
    "sitl.px4": {"sitl.px4"},
    "sitl.vehicle": {"sitl.vehicle", "sitl.world", "sitl.px4"},
    "sitl.mavlink": {"sitl.mavlink", "sitl.vehicle", "sitl.px4"},
    "sitl.embedded": {"sitl.embedded", "sitl.mavlink", "sitl.vehicle", "sitl.world"},
}
#: The controllers: pure, testable alone (mavquad/control/README.md).
CONTROL_MAY_IMPORT = {"mavquad.control", "mavquad.frames", "mavquad.vehicle", "mavquad._xp", "mavquad._jit"}


def layer(module: str) -> int:
    """Rank of a project module: 0 flight software, 1 simulator, 2 studies, 3 command line."""
    if module in COMMAND_LINE:
        return 3
    return {"mavquad": 0, "sitl": 1, "studies": 2}[module.split(".")[0]]


def room(module: str, rooms) -> str | None:
    """The longest key of ``rooms`` that ``module`` is, or lies under."""
    best = None
    for r in rooms:
        if (module == r or module.startswith(r + ".")) and (best is None or len(r) > len(best)):
            best = r
    return best


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(source: str, module: str, is_package: bool = False):
    """``(line, imported module)`` for every import of a project module in ``source``.

    ``from a import b`` yields ``a.b`` when that names a module of the project and ``a`` when it
    names an attribute; relative imports are resolved against ``module``.
    """
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if is_package else module.split(".")[:-1]
                pkg = pkg[:len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.append((node.lineno, sub if _is_module(sub) else base))
    return [(line, m) for line, m in out if m.split(".")[0] in PACKAGES]


def _is_module(dotted: str) -> bool:
    p = ROOT.joinpath(*dotted.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def violations(module: str, source: str, is_package: bool = False) -> list[str]:
    """Every import in ``source`` (the text of ``module``) against the direction, as text."""
    found = []
    own = layer(module)
    for line, target in imports(source, module, is_package):
        where = f"{module}:{line} imports {target}"
        if layer(target) > own:
            found.append(f"{where}: {LAYERS[own]} must not import {LAYERS[layer(target)]}")
            continue
        r = room(module, SITL_ROOMS)
        if r is not None and target.startswith("sitl.") and room(target, SITL_ROOMS) not in SITL_ROOMS[r]:
            found.append(f"{where}: {r} may import only {sorted(SITL_ROOMS[r])} from sitl")
        if (module.startswith("mavquad.control.") and target.startswith("mavquad.")
                and room(target, CONTROL_MAY_IMPORT) is None):
            found.append(f"{where}: controllers may import only {sorted(CONTROL_MAY_IMPORT)}")
    return found


def project_modules():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            yield module_name(path), path


def test_every_project_module_is_in_a_layer():
    names = [name for name, _ in project_modules()]
    assert "sitl.px4.commander" in names and "studies.reproduce" in names and "mavquad.cli" in names
    for name in names:
        layer(name)
        if name.startswith("sitl.") and name not in COMMAND_LINE:
            assert room(name, SITL_ROOMS) is not None, f"{name}: add it to a room of SITL_ROOMS"


def test_imports_follow_the_direction():
    found = []
    for name, path in project_modules():
        found += violations(name, path.read_text(), path.name == "__init__.py")
    assert not found, "imports against the direction (docs/architecture.md):\n" + "\n".join(found)


@pytest.mark.parametrize("module, source", [
    ("mavquad.mission", "from sitl.world.physics import rest_state"),       # flight software -> simulator
    ("mavquad.offboard", "def f():\n    import studies.direct"),            # a lazy import counts too
    ("sitl.embedded", "from studies import reproduce"),                     # simulator -> studies
    ("studies.basin", "from mavquad.cli import main"),                      # studies -> command line
    ("sitl.px4.commander", "from sitl.world import physics"),               # autopilot -> world
    ("sitl.world.wind", "from sitl.px4.parameters import ParamStore"),      # world -> autopilot
    ("sitl.px4.mc_att_control", "from ..mavlink import main"),              # relative, autopilot -> MAVLink
    ("mavquad.control.hosmc", "from mavquad.link import telemetry"),        # controller -> link
])
def test_the_checker_catches(module, source):
    assert violations(module, source), (module, source)


@pytest.mark.parametrize("module, source", [
    ("mavquad.cli", "from studies import reproduce\nfrom sitl.cli import run"),
    ("studies.direct", "from sitl.world.physics import Physics\nfrom mavquad.record import FlightRecord"),
    ("sitl.vehicle", "from sitl.px4.commander import Autopilot\nfrom sitl.world.physics import Physics"),
    ("sitl.mavlink.main", "from .receiver import MavlinkReceiver"),
])
def test_the_checker_lets_pass(module, source):
    assert violations(module, source) == []


# ---------------------------------------------------------------------------------------------------
# The tests' clocks (docs/results/test_suite.md): every test against the built-in SITL runs it in
# lockstep, so the machine's load cannot change its outcome, unless its subject is the wall clock
# itself (realtime streaming, the offboard-loss failsafe's timing, signing, Ctrl-C, MAVSDK); those
# carry ``@pytest.mark.wallclock`` (the test or its module's ``pytestmark``).
# ---------------------------------------------------------------------------------------------------

#: conftest.py's fixtures that start a SITL on the wall clock (unless told ``--lockstep``).
REALTIME_FIXTURES = frozenset({"sitl_process", "module_sitl_process", "sitl_server", "fault_link"})
_LOCKSTEP_WORDS = ("--lockstep", 'clock="lockstep"')


def _mark_names(decorators) -> set:
    names = set()
    for d in decorators:
        node = d.func if isinstance(d, ast.Call) else d
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute) and node.value.attr == "mark":
            names.add(node.attr)
    return names


def _module_marks(tree) -> set:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in node.targets):
            values = node.value.elts if isinstance(node.value, (ast.List, ast.Tuple)) else [node.value]
            return _mark_names(values)
    return set()


def _starts_realtime_sitl(text: str, names_used: set, realtime_names: set) -> bool:
    if any(w in text for w in _LOCKSTEP_WORDS):
        return False
    return '"-m", "sitl"' in text or bool(names_used & realtime_names)


def unmarked_wallclock_tests(source: str) -> list:
    """The tests in ``source`` that start a realtime built-in SITL (a realtime fixture, a
    ``python -m sitl`` without ``--lockstep``, or a module helper or fixture that does) and
    carry no ``wallclock`` mark."""
    tree = ast.parse(source)
    lines = source.splitlines()
    module_marks = _module_marks(tree)
    defs = []  # (node, its text, the names it uses or takes)
    for d in tree.body:
        if isinstance(d, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names = set()
            for n in ast.walk(d):
                if isinstance(n, ast.Name):
                    names.add(n.id)
                elif isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    names.update(a.arg for a in n.args.args)
            defs.append((d, "\n".join(lines[d.lineno - 1:d.end_lineno]), names))
    realtime = set(REALTIME_FIXTURES)
    for _ in range(3):  # helpers and fixtures built on each other
        for d, text, names in defs:
            if not d.name.startswith("test_") and _starts_realtime_sitl(text, names, realtime):
                realtime.add(d.name)
    return [d.name for d, text, names in defs
            if isinstance(d, (ast.FunctionDef, ast.AsyncFunctionDef)) and d.name.startswith("test_")
            and _starts_realtime_sitl(text, names, realtime)
            and "wallclock" not in module_marks | _mark_names(d.decorator_list)]


def test_every_test_on_a_realtime_sitl_is_marked_wallclock():
    found = [f"{p.name}::{name}" for p in sorted((ROOT / "tests").glob("test_*.py"))
             for name in unmarked_wallclock_tests(p.read_text())]
    assert not found, "start a realtime SITL without @pytest.mark.wallclock (lockstep, or mark why not):\n" + \
        "\n".join(found)


@pytest.mark.parametrize("source, found", [
    ("def test_a(sitl_process):\n    sitl_process(3)\n", ["test_a"]),
    ("def test_a(sitl_process):\n    sitl_process(3, '--lockstep')\n", []),
    ("import pytest\n@pytest.mark.wallclock\ndef test_a(fault_link):\n    pass\n", []),
    ("import pytest\npytestmark = pytest.mark.wallclock\ndef test_a(fault_link):\n    pass\n", []),
    ("import pytest\n@pytest.fixture\ndef s(module_sitl_process):\n    return 1\ndef test_a(s):\n    pass\n", ["test_a"]),
    ('def start():\n    Popen([sys.executable, "-m", "sitl"])\ndef test_a():\n    start()\n', ["test_a"]),
    ('def test_a():\n    Popen([sys.executable, "-m", "sitl", "--lockstep"])\n', []),
    ("def test_a(tmp_path):\n    pass\n", []),
])
def test_the_wallclock_checker(source, found):
    assert unmarked_wallclock_tests(source) == found


# ------------------------------------------------------------------ the real flights' slots

def _fly_chains(slots, chains) -> list:
    """Run ``chains`` ({name: (flights, est_s)}) through ``slots``, the first started first;
    returns the order the flights got their slot in."""
    import threading
    import time

    order = []

    def chain(name, n, est_s):
        for i in range(n):
            left = n - i
            with slots.slot(name, left * est_s, (left - 1) * est_s):
                order.append(name)
                time.sleep(0.02)
        slots.leave(name)

    threads = [threading.Thread(target=chain, args=(name, *spec)) for name, spec in chains.items()]
    for t in threads:
        t.start()
        time.sleep(0.005)
    for t in threads:
        t.join(10.0)
    return order


def test_a_chain_between_its_flights_keeps_its_turn_by_the_work_it_has_left():
    from conftest import _LongestChainFirst

    # one slot: the long chain (4 x 1 s) goes on while it has more left than the short one (2 s)
    order = _fly_chains(_LongestChainFirst(1), {"long": (4, 1.0), "short": (1, 2.0)})
    assert order == ["long", "long", "short", "long", "long"]
    # two slots, three chains: the shortest waits for the first slot freed by a chain that ends
    order = _fly_chains(_LongestChainFirst(2), {"a": (3, 1.0), "b": (1, 1.5), "c": (1, 0.5)})
    assert order.index("c") > order.index("b") and order.count("a") == 3
    # all queued, three slots, three chains: they fly at once (the longest's start wakes the next)
    import threading

    slots, inside, most = _LongestChainFirst(3), [], []
    slots.queue({"a": 3.0, "b": 2.0, "c": 1.0})
    all_in = threading.Barrier(3, timeout=5.0)

    def fly(name, work_s):
        with slots.slot(name, work_s):
            inside.append(name)
            most.append(len(inside))
            all_in.wait()  # BrokenBarrierError if they came one after the other
        slots.leave(name)

    threads = [threading.Thread(target=fly, args=a) for a in (("c", 1.0), ("b", 2.0), ("a", 3.0))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10.0)
    assert max(most) == 3 and not all_in.broken
    # chains queued before their threads start: the first to ask does not jump the longest
    slots = _LongestChainFirst(1)
    slots.queue({"short": 0.5, "long": 3.0})
    assert _fly_chains(slots, {"short": (1, 0.5), "long": (3, 1.0)}) == ["long", "long", "long", "short"]


class _FakeAutopilot:
    """What conftest's pre-arm guard uses of tests/real_autopilots.RealAutopilot."""

    def __init__(self, verdicts, kind="px4"):
        self.kind, self.alive, self.dirty, self.boots = kind, True, False, 1
        self.verdicts, self.checks, self.calls = list(verdicts), 0, []
        self.console = ""

    def log(self):
        return self.console

    def preflight_check(self):
        self.checks += 1
        return self.verdicts.pop(0) if self.verdicts else (True, [])

    def restart(self):
        self.calls.append("restart")
        self.dirty = False
        self.boots += 1

    def begin_ready_wait(self):
        self.calls.append("begin_ready_wait")

    def wait_ready(self, timeout_s):
        self.calls.append("wait_ready")


def test_a_shared_px4_failing_its_own_pre_arm_check_is_booted_again(monkeypatch):
    import conftest

    monkeypatch.setattr(conftest, "_PREARM_WAIT_S", 0.0)
    monkeypatch.setattr(conftest, "_PREARM_REBOOTS", [])
    said = []
    monkeypatch.setattr(conftest._ra, "say", said.append)
    # ready: checked once, nothing else
    ap = _FakeAutopilot([(True, [])])
    conftest._reboot_if_dirty(ap)
    assert ap.checks == 1 and ap.calls == [] and said == []
    # failing past the wait: booted again, PX4's reason said to the test and kept for the summary
    ap = _FakeAutopilot([(False, ["High Accelerometer Bias"])])
    conftest._reboot_if_dirty(ap)
    assert ap.calls == ["restart", "begin_ready_wait", "wait_ready"] and ap.boots == 2
    assert "High Accelerometer Bias" in said[0] and conftest._PREARM_REBOOTS == ["px4 boot 1: High Accelerometer Bias"]
    # a transient failure within the wait: no reboot
    monkeypatch.setattr(conftest, "_PREARM_WAIT_S", 5.0)
    monkeypatch.setattr(conftest.time, "sleep", lambda s: None)
    ap = _FakeAutopilot([(False, ["horizontal velocity unstable"]), (True, [])])
    conftest._reboot_if_dirty(ap)
    assert ap.checks == 2 and ap.calls == []
    # ArduCopter is not asked (no such check wired); a dirty one is booted again without asking
    ap = _FakeAutopilot([(False, ["x"])], kind="arducopter")
    conftest._reboot_if_dirty(ap)
    assert ap.checks == 0 and ap.calls == []
    ap = _FakeAutopilot([(False, ["x"])])
    ap.dirty = True
    conftest._reboot_if_dirty(ap)
    assert ap.checks == 0 and ap.calls[0] == "restart"
    # a sensor failover on the console (PX4 v1.15.2's own words, ci31a): booted again, even if the
    # check would pass in a window where the data came back
    ap = _FakeAutopilot([(True, [])])
    ap.console = ("INFO  [logger] closed logfile, bytes written: 8864944\n"
                  "ERROR [vehicle_magnetometer] MAG #0 failed:  TIMEOUT!\t\n"
                  "WARN  [health_and_arming_checks] Preflight Fail: No valid data from Compass 0\n")
    said.clear()
    conftest._reboot_if_dirty(ap)
    assert ap.checks == 0 and ap.calls == ["restart", "begin_ready_wait", "wait_ready"]
    assert "MAG #0: TIMEOUT" in said[0] and conftest._PREARM_REBOOTS[-1] == "px4 boot 1: sensor failover (MAG #0: TIMEOUT)"
    # ... not a failure named otherwise ("LED: open /dev/led0 failed (22)" is in every boot's console)
    ap = _FakeAutopilot([(True, [])])
    ap.console = "INFO  [commander] LED: open /dev/led0 failed (22)\nERROR [param] Parameter X not found.\n"
    conftest._reboot_if_dirty(ap)
    assert ap.checks == 1 and ap.calls == []


def test_the_shared_px4_is_a_booting_one_only_once_and_only_before_it_is_ready(monkeypatch):
    import conftest

    ap = _FakeAutopilot([])
    ap.ready_after_s, ap.log = None, lambda: "INFO  [commander] Armed by external command\n"
    monkeypatch.setattr(conftest, "_SHARED_AUTOPILOTS", {"px4": ap})
    monkeypatch.setattr(conftest, "_HANDED_OUT", set())
    monkeypatch.setattr(conftest._ra, "unavailable_reason", lambda kind: None)
    assert conftest._booting_shared("px4") is ap
    assert conftest._booting_shared("px4") is None  # had by a test: no longer booting now
    monkeypatch.setattr(conftest, "_HANDED_OUT", set())
    ap.log = lambda: "INFO  [commander] Ready for takeoff!\n"
    assert conftest._booting_shared("px4") is None  # ready: a test of a booting PX4 needs its own
    ap.log, ap.boots = (lambda: ""), 2
    assert conftest._booting_shared("px4") is None  # booted again: not the session's first boot
