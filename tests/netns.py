"""Two test hosts on one machine: network namespaces joined by a veth pair.

Import the fixture into a test module (``from netns import two_hosts``) and use::

    def test_across_hosts(two_hosts):
        a, b = two_hosts
        router = a.spawn([sys.executable, "-u", "-m", "gcs_bridge.cli", "router", "--listen", f"tcp/{a.address}:7446"])
        router.wait_for("mavquad router: listening", timeout_s=20)
        result = b.run(["ip", "-brief", "address"], timeout_s=10)

Each host is a namespace with loopback up and one end of a veth pair carrying a
/30 address; the addresses exist only on those two devices and the namespaces
have no other route, so nothing a test sends there can leave the machine. The
veth ends are created directly inside their namespaces, never in the caller's.

Names carry this process's pid (``mqtest-<pid>-<n>-a``), so parallel runs never
collide, and a run first deletes the namespaces of runs whose process is gone.
Teardown, also after a failure: every process spawned through a host is
stopped (SIGTERM to its group, then SIGKILL), then whatever still lives in the
namespace (daemons that left their group, such as Ray's), then the namespaces.
Where namespaces cannot be made (not root, no ``ip``, EPERM), the fixture skips
the test and says why.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from itertools import count
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PREFIX = "mqtest-"
SUBNET = "10.213.0."          # a /30 that exists only on the two veth ends
ADDRESSES = (SUBNET + "1", SUBNET + "2")
PREFIX_LEN = 30
DEVICE = "veth0"              # the same name in each namespace: names are per namespace
IP_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 10.0
MAX_LINES = 20_000            # kept per process; older lines are dropped
MAX_WAKEUPS = 1_000_000       # bounds every wait loop besides its deadline

_pair_numbers = count()


class NamespaceUnavailable(RuntimeError):
    """This machine will not give us network namespaces (the reason is the message)."""


def _ip(*args: str, timeout_s: float = IP_TIMEOUT_S, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=timeout_s)
    if check and proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, ["ip", *args], proc.stdout, proc.stderr)
    return proc


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


class HostProcess:
    """A process started in a namespace: its output is drained by a thread for
    its whole life (a full pipe would stall it), and kept in ``lines``."""

    def __init__(self, argv: Sequence[str], process: subprocess.Popen) -> None:
        self.argv = list(argv)
        self.process = process
        self.lines: list[str] = []
        self._new_line = threading.Condition()
        self._eof = False
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for raw in self.process.stdout:
            with self._new_line:
                self.lines.append(raw.rstrip("\n"))
                if len(self.lines) > MAX_LINES:
                    del self.lines[: len(self.lines) - MAX_LINES]
                self._new_line.notify_all()
        with self._new_line:
            self._eof = True
            self._new_line.notify_all()

    def wait_for(self, match: str | Callable[[str], bool], timeout_s: float) -> str | None:
        """The first line (from the start) that starts with ``match`` or satisfies
        it; None if the process ends or ``timeout_s`` passes first."""
        test = match if callable(match) else (lambda line: line.startswith(match))
        end = time.monotonic() + timeout_s
        seen = 0
        with self._new_line:
            for _ in range(MAX_WAKEUPS):
                for line in self.lines[seen:]:
                    if test(line):
                        return line
                seen = len(self.lines)
                left = end - time.monotonic()
                if self._eof or left <= 0:
                    return None
                self._new_line.wait(min(left, 1.0))
            return None

    def output(self) -> str:
        with self._new_line:
            return "\n".join(self.lines)

    def wait(self, timeout_s: float) -> int | None:
        """Exit code, or None if it still runs after ``timeout_s``."""
        try:
            return self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float = STOP_TIMEOUT_S, *, group: bool = True) -> int:
        """SIGTERM the process group (or, with ``group=False``, only the process, for
        a supervisor that stops its children in its own order), SIGKILL the group
        if it lingers; the exit code."""
        if self.process.poll() is None:
            if group:
                _signal_group(self.process.pid, signal.SIGTERM)
            else:
                try:
                    self.process.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
            if self.wait(timeout_s) is None:
                _signal_group(self.process.pid, signal.SIGKILL)
                self.process.wait(timeout=timeout_s)
        self._reader.join(timeout_s)
        return self.process.returncode


@dataclass
class Host:
    """One network namespace: ``address`` is its veth address, the only one it has
    besides loopback."""

    name: str
    address: str
    device: str = DEVICE
    processes: list[HostProcess] = field(default_factory=list)

    def command(self, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.name, *argv]

    def spawn(self, argv: Sequence[str], *, env: dict[str, str] | None = None,
              cwd: str | os.PathLike | None = REPO) -> HostProcess:
        """Start ``argv`` inside this namespace, in a new process group, stdout and
        stderr merged; stopped at teardown if the test has not stopped it."""
        proc = subprocess.Popen(self.command(argv), cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                errors="replace", start_new_session=True)
        hp = HostProcess(argv, proc)
        self.processes.append(hp)
        return hp

    def run(self, argv: Sequence[str], *, timeout_s: float, env: dict[str, str] | None = None,
            cwd: str | os.PathLike | None = REPO) -> subprocess.CompletedProcess:
        """Run ``argv`` inside this namespace to its end (bounded); output captured.
        On timeout its whole group is killed and TimeoutExpired raised."""
        proc = subprocess.Popen(self.command(argv), cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                errors="replace", start_new_session=True)
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _signal_group(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=STOP_TIMEOUT_S)
            raise
        return subprocess.CompletedProcess(list(argv), proc.returncode, out, err)

    def pids(self) -> list[int]:
        """Every process living in this namespace, whoever started it."""
        proc = _ip("netns", "pids", self.name, check=False)
        return [int(p) for p in proc.stdout.split() if p.isdigit()]

    def stop_all(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        for hp in reversed(self.processes):
            try:
                hp.stop(timeout_s)
            except Exception:
                pass
        _kill_namespace_processes(self.name, timeout_s)


@dataclass
class TwoHosts:
    a: Host
    b: Host

    def __iter__(self) -> Iterator[Host]:
        return iter((self.a, self.b))


def _kill_namespace_processes(name: str, timeout_s: float) -> None:
    """SIGTERM everything in the namespace, SIGKILL what is left after timeout_s."""
    for sig, wait_s in ((signal.SIGTERM, timeout_s), (signal.SIGKILL, timeout_s)):
        pids = [int(p) for p in _ip("netns", "pids", name, check=False).stdout.split() if p.isdigit()]
        if not pids:
            return
        for pid in pids:
            try:
                os.kill(pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
        end = time.monotonic() + wait_s
        for _ in range(MAX_WAKEUPS):
            if time.monotonic() >= end or not any(_pid_alive(p) for p in pids):
                break
            time.sleep(0.05)


def _delete_namespace(name: str) -> None:
    _kill_namespace_processes(name, STOP_TIMEOUT_S)
    _ip("netns", "delete", name, check=False)


def remove_stale_namespaces() -> list[str]:
    """Delete the namespaces of earlier runs whose pytest process is gone."""
    listing = _ip("netns", "list", check=False).stdout
    removed = []
    for line in listing.splitlines():
        name = line.split()[0] if line.split() else ""
        m = re.fullmatch(re.escape(PREFIX) + r"(\d+)-\d+-[ab]", name)
        if m and not _pid_alive(int(m.group(1))):
            _delete_namespace(name)
            removed.append(name)
    return removed


def check_namespaces_possible() -> None:
    """Raise NamespaceUnavailable with the reason when this machine cannot do it."""
    if os.geteuid() != 0:
        raise NamespaceUnavailable("network namespaces need root (ip netns add); running as uid %d" % os.geteuid())
    if shutil.which("ip") is None:
        raise NamespaceUnavailable("no `ip` command (iproute2) on this machine")


def create_two_hosts() -> TwoHosts:
    """Make the pair; on any failure undo what was made and raise
    NamespaceUnavailable (EPERM and the like) or the error."""
    check_namespaces_possible()
    remove_stale_namespaces()
    n = next(_pair_numbers)
    base = f"{PREFIX}{os.getpid()}-{n}-"
    hosts = TwoHosts(Host(base + "a", ADDRESSES[0]), Host(base + "b", ADDRESSES[1]))
    made: list[str] = []
    try:
        for host in hosts:
            proc = _ip("netns", "add", host.name, check=False)
            if proc.returncode != 0:
                raise NamespaceUnavailable(f"ip netns add {host.name} failed: {proc.stderr.strip()}")
            made.append(host.name)
        _ip("link", "add", DEVICE, "netns", hosts.a.name, "type", "veth",
            "peer", "name", DEVICE, "netns", hosts.b.name)
        for host in hosts:
            _ip("-n", host.name, "link", "set", "lo", "up")
            # no IPv6 link-local address either: the /30 is the device's only address
            _ip("-n", host.name, "link", "set", host.device, "addrgenmode", "none")
            _ip("-n", host.name, "address", "add", f"{host.address}/{PREFIX_LEN}", "dev", host.device)
            _ip("-n", host.name, "link", "set", host.device, "up")
        return hosts
    except subprocess.CalledProcessError as exc:
        for name in made:
            _delete_namespace(name)
        raise NamespaceUnavailable(f"{' '.join(exc.cmd)} failed: {(exc.stderr or '').strip()}") from None
    except BaseException:
        for name in made:
            _delete_namespace(name)
        raise


def destroy_two_hosts(hosts: TwoHosts) -> None:
    for host in hosts:
        host.stop_all()
    for host in hosts:
        _delete_namespace(host.name)   # deleting a namespace removes its veth end, and so the pair


@pytest.fixture
def two_hosts() -> Iterator[TwoHosts]:
    """Two namespaces ``a`` and ``b`` on one /30 (10.213.0.1 and .2); see the module docstring."""
    try:
        hosts = create_two_hosts()
    except NamespaceUnavailable as exc:
        pytest.skip(f"no network namespaces here: {exc}")
    try:
        yield hosts
    finally:
        destroy_two_hosts(hosts)
